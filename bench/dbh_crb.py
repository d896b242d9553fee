"""Cylinder fits against the Cramer-Rao bound: the geometry of issue 3's check (r 15 cm, 500 points, sigma 5 mm).

    nice -n 10 .venv/bin/python bench/dbh_crb.py [--trials 200]

For each arc (90-360 degrees), ``--trials`` cylinders tilted 0-15 degrees (``tests/test_dbh_fit.make_cylinder``)
are fitted in one batch by A_LLS + C_NLS and by A_N + C_NLS; prints the diameter's Cramer-Rao bound
(``tests/test_dbh_fit.cramer_rao_diameter``), the RMS error, the bias, and how many fits landed more
than 5 bounds off (a wrong local minimum; left out of the RMS and the bias).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_dbh_fit import cramer_rao_diameter, make_cylinder  # noqa: E402

from dbh.fit import estimate_normals, fit_cylinder_batch  # noqa: E402


WILD_CRB = 5.0
"""A fit more than this many bounds off is counted as a wrong local minimum (and left out of the RMS and bias)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print("| arc (deg) | CRB of the diameter (mm) | method | RMS error (mm) | RMS / CRB | bias (mm) | fits > 5 CRB off |")
    print("|---|---|---|---|---|---|---|")
    for arc in (90, 120, 180, 270, 360):
        bound = 1000 * cramer_rao_diameter(0.15, arc, 500, 0.005)
        clouds = [make_cylinder(rng, 0.15, arc, rng.uniform(0, 15))[0] for _ in range(args.trials)]
        points = np.stack(clouds)
        normals = np.stack([estimate_normals(p, 20) for p in clouds])
        for axis in ("A_LLS", "A_N"):
            fit = fit_cylinder_batch(points, np.ones(points.shape[:2], bool), normals, axis_method=axis,
                                     cylinder_method="C_NLS", nls_iterations=20, rng=rng, restart_from_normals=True)
            error = 1000 * (2 * fit.radius - 0.30)
            wild = ~(np.abs(error) <= WILD_CRB * bound)
            good = error[~wild]
            rms = np.sqrt(np.mean(good**2))
            print(f"| {arc} | {bound:.2f} | {axis} + C_NLS | {rms:.2f} | {rms / bound:.2f} | {np.mean(good):+.2f} | "
                  f"{int(wild.sum())} of {args.trials} |")


if __name__ == "__main__":
    main()
