"""DBH bias of stems seen from one side only, with the lidar's range noise along the rays.

    .venv/bin/python bench/dbh_onesided.py [--trees 300] [--seed 1]

Ray-casts vertical stems (DBH 12-40 cm) from one, two or four viewpoints 6 m away (0.2 degree azimuth
steps, 32 lasers over +-10 degrees, sensor 0.9 m up), adds Gaussian range noise along each ray, and runs
the DBH library's default method (boxes given, flat ground) three ways: the plain geometric fit
(``noise_correction`` off, the method before the fix), the default (the corrected score, rays placed from
the arc each sub-slice covers, sigma estimated from the residuals) and the same given each point's
viewpoint. Prints bias, median and RMSE of the DBH error (cm) per case, and the one-sided case with other
settings: with 1-2 cm range noise a one-sided arc is fitted too small by the geometric fit, and trimming
less makes it worse, so the bias is in the least-squares fit of a noisy half arc, not in the outlier
rejection (``dbh.fit.debias_cylinders`` has the mechanism).
"""

from __future__ import annotations

import argparse

import numpy as np

from dbh.config import DbhConfig
from dbh.estimate import TreeBox, estimate_trees
from dbh.ground import GroundModel

LIDAR_HEIGHT_M = 0.9


def ray_cast_stems(n_trees: int, rng: np.random.Generator, range_sigma_m: float, viewpoints: list[np.ndarray]):
    """Points (N,3), one box per stem, the true DBH (m) of stems 10 m apart seen from ``viewpoints`` (offsets, m),
    and each point's sensor position (N,3)."""
    elevations = np.radians(np.linspace(-10.0, 10.0, 32))
    points, boxes, truth, origins = [], [], [], []
    for i in range(n_trees):
        radius = rng.uniform(0.06, 0.2)
        centre = np.array([10.0 * i, 0.0])
        truth.append(2 * radius)
        for offset in viewpoints:
            sensor = centre + offset
            to_centre = centre - sensor
            half = np.arcsin(radius / np.linalg.norm(to_centre))
            azimuth = np.arctan2(to_centre[1], to_centre[0]) + np.arange(-half, half, np.radians(0.2))
            dirs = np.c_[np.cos(azimuth), np.sin(azimuth)]
            oc = sensor - centre
            b = dirs @ oc
            disc = b * b - (oc @ oc - radius**2)
            hit = disc > 0
            horizontal = -b[hit] - np.sqrt(disc[hit])  # first intersection, metres along the horizontal ray
            for elevation in elevations:
                z = LIDAR_HEIGHT_M + horizontal * np.tan(elevation)
                keep = (z > 0.9) & (z < 1.7)
                noisy = horizontal[keep] + rng.normal(0.0, range_sigma_m, keep.sum()) * np.cos(elevation)
                xy = sensor + dirs[hit][keep] * noisy[:, None]
                points.append(np.c_[xy, z[keep]])
                origins.append(np.tile([sensor[0], sensor[1], LIDAR_HEIGHT_M], (int(keep.sum()), 1)))
        boxes.append(TreeBox(i, centre[0] - 0.5, centre[1] - 0.5, 0.0, centre[0] + 0.5, centre[1] + 0.5, 3.0))
    return np.concatenate(points), boxes, np.array(truth), np.concatenate(origins)


def score(points, boxes, truth, viewpoints=None, use_viewpoints: bool = False, **overrides) -> str:
    results = estimate_trees(points, boxes, GroundModel.flat_ground(0.0), DbhConfig(**overrides),
                             viewpoints=viewpoints if use_viewpoints else None)
    dbh = np.array([r.dbh_m for r in results])
    ok = np.isfinite(dbh)
    err = 100 * (dbh - truth)[ok]
    return f"ok {ok.sum():3d}/{len(truth)}  bias {err.mean():+.2f}  median {np.median(err):+.2f}  RMSE {np.sqrt(np.mean(err**2)):.2f} cm"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    views = {"one side": [np.array([-6.0, 0.0])],
             "two sides": [np.array([-6.0, 0.0]), np.array([6.0, 0.0])],
             "four sides": [np.array([-6.0, 0.0]), np.array([6.0, 0.0]), np.array([0.0, 6.0]), np.array([0.0, -6.0])]}
    print("| views | range noise | geometric fit (noise_correction off) | default (corrected, no viewpoints) | corrected with viewpoints |")
    print("|---|---|---|---|---|")
    for name, viewpoints in views.items():
        for sigma in (0.005, 0.01, 0.02):
            cloud = ray_cast_stems(args.trees, np.random.default_rng(args.seed), sigma, viewpoints)
            print(f"| {name} | {100 * sigma:.1f} cm | {score(*cloud, noise_correction=False)} | {score(*cloud)} | "
                  f"{score(*cloud, use_viewpoints=True)} |", flush=True)
    cloud = ray_cast_stems(args.trees, np.random.default_rng(args.seed), 0.02, views["one side"])
    print("\none side, 2 cm range noise, other settings:\n| setting | result |\n|---|---|")
    for overrides in ({"noise_correction": False}, {"noise_correction": False, "ransac_eps_m": 0.04},
                      {"noise_correction": False, "cylinder": "none"}, {"noise_correction": False, "n_cyls": 1},
                      {}, {"ransac_eps_m": 0.04}, {"n_cyls": 1}, {"range_noise_m": 0.02}, {"range_noise_m": 0.02, "use_viewpoints": True}):
        print(f"| {overrides or 'default'} | {score(*cloud, **overrides)} |", flush=True)


if __name__ == "__main__":
    main()
