"""Does dbh_sigma_m's map term follow the error on SLAM maps? Graph and ICP-only maps of the same 30 s drives.

    nice -n 10 .venv/bin/python bench/dbh_sigma_map.py

The map term of ``dbh_sigma_m`` is the shell thickness beyond the sensor's (``dbh.surface_noise_m``) times
``dbh.estimate.MAP_ERROR_RATIO`` (1). This takes the SLAM maps of ``bench/dbh_sigma.py`` (graph mode, the
calibration map mature seed 1 and the held-out mixed seed 2, cached under ``runs/cache/``) and an ICP-only map of
each bag (``treeslam map --mode icp``, made on first use), scores every tree's DBH weighted by the map's hit counts
(as ``treeslam map`` does), and splits each sigma into the map term and the rest (the same fit with the map term
off). It prints, per map: the RMSE, the medians of both parts, the correlation of |error| with the map term, and the
coverage within 1 and 2 sigma at ratio 1 and at the ratio of maximum likelihood on the calibration maps.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import dbh_sigma  # noqa: E402

CALIBRATION = ("mature", 1)
HELD_OUT = ("mixed", 2)


def icp_map(site: str, seed: int) -> Path:
    """The ICP-only map of ``bench/dbh_sigma.py``'s SLAM bag of ``site``/``seed`` (made on first use)."""
    base = dbh_sigma.slam_map(site, seed)
    out = base / "map-icp"
    if not (out / "map.ply").is_file():
        exe = str(Path(sys.executable).parent / "treeslam")
        subprocess.run([exe, "map", str(base / "sim" / "sim.bag"), "--mode", "icp", "--out", str(out), "--anchor",
                        str(base / "sim" / "truth" / "trajectory.tum"), "--force"], check=True)
    return out / "map.ply"


def split_sigma(map_path: Path, base: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per scored ok tree: DBH error (m), the sigma without the map term, and the map term (m)."""
    from treeslam.config import load_config

    config = load_config()
    no_map_term = config.model_copy(update={"dbh": config.dbh.model_copy(update={"surface_noise_m": 0.5})})
    dbh, sigma, ok, truth_dbh, _ = dbh_sigma.map_scores(map_path, base, config)
    dbh_rest, rest, _, truth_rest, _ = dbh_sigma.map_scores(map_path, base, no_map_term)
    if not (np.array_equal(truth_dbh, truth_rest) and np.allclose(dbh, dbh_rest, equal_nan=True)):
        raise RuntimeError(f"{map_path}: the map term changed which trees match or their DBH")
    error = dbh - truth_dbh
    good = ok & np.isfinite(error) & (np.abs(np.nan_to_num(error, nan=1.0)) <= 0.2)
    map_term = np.sqrt(np.maximum(sigma**2 - rest**2, 0.0))
    return error[good], rest[good], map_term[good]


def coverage(data: tuple, ratio: float) -> tuple[float, float]:
    error, rest, map_term = data
    sigma = np.sqrt(rest**2 + (ratio * map_term) ** 2)
    return float(np.mean(np.abs(error) <= sigma)), float(np.mean(np.abs(error) <= 2 * sigma))


def neg_log_likelihood(ratio: float, maps: list[tuple]) -> float:
    """Gaussian negative log-likelihood per tree, every map weighted alike."""
    total = 0.0
    for error, rest, map_term in maps:
        variance = rest**2 + (ratio * map_term) ** 2
        total += float(np.mean(np.log(variance) + error**2 / variance))
    return total


def main() -> None:
    data = {}
    for site, seed in (CALIBRATION, HELD_OUT):
        base = dbh_sigma.slam_map(site, seed)
        for mode, path in (("graph", base / "map" / "map.ply"), ("icp", icp_map(site, seed))):
            data[(site, seed, mode)] = split_sigma(path, base)
    calibration = [v for (s, n, _), v in data.items() if (s, n) == CALIBRATION]
    fitted = minimize_scalar(lambda r: neg_log_likelihood(r, calibration), bounds=(0.0, 3.0), method="bounded").x
    print(f"map-term ratio of maximum likelihood on {CALIBRATION[0]} seed {CALIBRATION[1]} (graph + icp maps): {fitted:.2f}\n")
    print("| map | split | trees | RMSE cm | median rest cm | median map term cm | corr(abs error, map term) "
          "| within 1 / 2 sigma, ratio 1 | same, ratio %.2f |" % fitted)
    print("|---|---|---|---|---|---|---|---|---|")
    for (site, seed, mode), d in data.items():
        error, rest, map_term = d
        split = "calibration" if (site, seed) == CALIBRATION else "held out"
        c1, c2 = coverage(d, 1.0)
        f1, f2 = coverage(d, fitted)
        print(f"| {site} seed {seed}, {mode} | {split} | {len(error)} | {100 * np.sqrt(np.mean(error**2)):.2f} | "
              f"{100 * np.median(rest):.2f} | {100 * np.median(map_term):.2f} | {np.corrcoef(np.abs(error), map_term)[0, 1]:+.2f} | "
              f"{100 * c1:.0f} / {100 * c2:.0f} % | {100 * f1:.0f} / {100 * f2:.0f} % |")


if __name__ == "__main__":
    main()
