"""The mechanism of the one-sided thin bias: range noise along the rays, not along the normals.

    .venv/bin/python bench/dbh_raynoise.py [--sets 100] [--points 600] [--seed 1]

Controlled experiment on exact vertical cylinders seen from one side (a sensor 6 m away on -x, horizontal
rays uniform in azimuth over the stem, heights uniform over 0.6 m, no RANSAC trimming: eps = 5 sigma), with
the same Gaussian noise applied three ways: along the rays (the lidar), along the surface normals (radial),
and isotropic in the horizontal plane. Prints the mean radius error (mm) of the geometric fit (C_NLS from a
vertical axis) and of the corrected score (``dbh.fit.debias_cylinders``) given the viewpoints or placing the
rays from the arc (with the true sigma, and with sigma estimated from the residuals as by default), with the second-order prediction -2.2 sigma^2 / r for the rays (a half arc: the
tangential noise at the silhouette pushes points out by delta^2 / 2r, and its coupling with the radial part
pulls the centre toward the sensor; the half arc's centre-radius correlation turns both into a small radius).
The radial and isotropic rows show what the correction does when its noise model is wrong.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dbh.fit import fit_cylinder_batch  # noqa: E402

DISTANCE_M = 6.0


def one_sided(rng: np.random.Generator, sets: int, n: int, radius: float, sigma: float, mode: str):
    """Points (sets, n, 3) of a half cylinder seen from (-6, 0) with noise ``mode``, and the sensor of each point."""
    sensor = np.array([-DISTANCE_M, 0.0])
    half = np.arcsin(radius / DISTANCE_M)
    azimuth = rng.uniform(-half, half, (sets, n)) * 0.999
    dirs = np.stack([np.cos(azimuth), np.sin(azimuth)], axis=-1)
    b = dirs @ sensor
    hit = sensor + dirs * (-b - np.sqrt(b * b - (sensor @ sensor - radius**2)))[..., None]
    if mode == "rays":
        xy = hit + dirs * rng.normal(0.0, sigma, (sets, n, 1))
    elif mode == "normals":
        xy = hit + hit / radius * rng.normal(0.0, sigma, (sets, n, 1))
    else:
        xy = hit + rng.normal(0.0, sigma, (sets, n, 2))
    points = np.concatenate([xy, rng.uniform(-0.3, 0.3, (sets, n, 1))], axis=-1)
    return points, np.broadcast_to(np.array([-DISTANCE_M, 0.0, 0.0]), points.shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=100)
    parser.add_argument("--points", type=int, default=600)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print("| noise | radius cm | sigma cm | predicted mm | geometric mm | corrected, viewpoints mm | corrected, arc mm | "
          "corrected, arc, sigma estimated mm |")
    print("|---|---|---|---|---|---|---|---|")
    for mode in ("rays", "normals", "isotropic"):
        for radius in (0.08, 0.15):
            for sigma in (0.005, 0.01, 0.02):
                points, views = one_sided(rng, args.sets, args.points, radius, sigma, mode)
                mask = np.ones(points.shape[:2], bool)
                common = dict(cylinder_method="C_NLS", eps=5 * sigma, nls_iterations=20)
                fits = [fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(0), **common),
                        fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(0), noise_correction=True,
                                           viewpoints=views, noise_sigma=sigma, **common),
                        fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(0), noise_correction=True,
                                           noise_sigma=sigma, **common),
                        fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(0), noise_correction=True, **common)]
                errors = [f"{1000 * np.nanmean(f.radius - radius):+.2f}" for f in fits]
                predicted = f"{-2200 * sigma**2 / radius:+.2f}" if mode == "rays" else ""
                print(f"| {mode} | {100 * radius:.0f} | {100 * sigma:.1f} | {predicted} | " + " | ".join(errors) + " |", flush=True)


if __name__ == "__main__":
    main()
