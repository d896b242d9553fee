"""Tape correction (``dbh.tape_correction``): DBH RMSE and bias per site, map and species, off and on.

    nice -n 10 .venv/bin/python bench/dbh_tape.py [--seeds 1 2] [--sites young mixed mature maple]
                                                 [--calibrate] [--table] [--timing]

The truth-pose maps of ``bench/dbh_sigma.py`` ("loop": every 5th scan of the 0.5 m/s loop, stems
seen from several sides; "30 s": the first 30 s at 1 m/s, mostly one side), the default method, the
same scoring (failures and |error| > 20 cm left out). The truth is the simulator's tape DBH (convex
hull of the stem mesh's cross-section at 1.3 m / pi). ``--calibrate`` picks ``bark_visibility``
minimising the spread (variance) of the four sites' DBH biases on the seed-1 loop maps: the correction
must remove what differs between rough and smooth bark, not a bias common to all sites (which is not
the bark's), and site means are not attenuated by the per-stem noise of the relief estimate as a
per-stem least squares would be; seed 2 and the 30 s maps are held out; ``--table`` regenerates ``dbh.bark.TAPE_EXCESS_TABLE`` (about a minute);
``--timing`` prints ``fit_slices``' time off and on (medians of 3, alternating) on each site's first-seed loop map.
Species come from the cached site maps (``bench/dbh_data.py``). Reruns take about two minutes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from dbh_data import CACHE, SITES  # noqa: E402
from dbh_sigma import MAX_ERROR_M, short_drive_slices  # noqa: E402
from dbh_table import site_slices  # noqa: E402

from dbh.bark import TABLE_RELATIVE_SD, TABLE_RIDGES, simulate_tape_excess, stand_tape_excess  # noqa: E402
from dbh.config import DbhConfig  # noqa: E402
from dbh.estimate import fit_slices  # noqa: E402

KINDS = ("loop", "30 s")


def species_of(site: str, seed: int) -> dict[int, str]:
    """Tree id -> species of a site's simulation (from the cached loop map's truth)."""
    trees = np.load(CACHE / f"dbh_{site}_s5_seed{seed}.npz")["trees"]
    return {int(t["tree_id"]): str(t["species"]) for t in trees}


def tree_rows(site: str, seed: int, kind: str, config: DbhConfig) -> dict:
    """Per scored tree: truth, uncorrected DBH, measured relief variance, shell, species (corrected fit of ``config``)."""
    slices, truth = (site_slices if kind == "loop" else short_drive_slices)(site, config, seed=seed)
    results = fit_slices(slices, config)
    species = species_of(site, seed)
    ok = np.array([r.status == "ok" for r in results])
    excess = np.array([r.extra.get("tape_excess_m", 0.0) for r in results])
    return {"truth": truth["dbh_m"], "ok": ok, "fit": np.array([r.dbh_m for r in results]) - excess,
            "relief": np.array([r.extra.get("bark_relief_var_m2", np.nan) for r in results]),
            "noise": np.array([r.extra.get("bark_relief_noise_m4", np.nan) for r in results]),
            "shell": np.array([r.extra.get("shell_m", np.nan) for r in results]),
            "species": np.array([species.get(int(i), "?") for i in slices.tree_ids])}


def corrected(rows: dict, visibility: float | None) -> np.ndarray:
    """DBH (m) of ``rows`` with the tape correction at ``visibility`` (None: off)."""
    if visibility is None:
        return rows["fit"]
    return rows["fit"] + stand_tape_excess(rows["relief"], rows["noise"], rows["fit"] / 2, rows["shell"], visibility, rows["ok"])


def scored_errors(dbh: np.ndarray, rows: dict, select: np.ndarray | None = None) -> np.ndarray:
    """DBH errors (m) of the scored trees (ok, |error| <= 20 cm), optionally of a subset."""
    error = dbh - rows["truth"]
    good = rows["ok"] & np.isfinite(error) & (np.abs(np.nan_to_num(error, nan=1.0)) <= MAX_ERROR_M)
    return error[good if select is None else good & select]


def stats(dbh: np.ndarray, rows: dict, select: np.ndarray | None = None) -> tuple[int, float, float]:
    """Trees, RMSE (cm) and bias (cm) of the scored trees (ok, |error| <= 20 cm), optionally a subset."""
    e = scored_errors(dbh, rows, select)
    if len(e) == 0:
        return 0, float("nan"), float("nan")
    return len(e), 100 * float(np.sqrt(np.mean(e**2))), 100 * float(np.mean(e))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--sites", nargs="+", default=list(SITES), choices=SITES)
    parser.add_argument("--calibrate", action="store_true")
    parser.add_argument("--table", action="store_true")
    parser.add_argument("--visibility", type=float, default=None, help="bark_visibility to use (default: the config's)")
    parser.add_argument("--timing", action="store_true", help="time fit_slices off and on per site (first seed's loop map)")
    parser.add_argument("--sweep", type=float, nargs="*", default=None, help="print the bias per map at these bark_visibility")
    args = parser.parse_args()
    started = time.perf_counter()
    if args.table:
        table = [[simulate_tape_excess(s, k, samples=400) for s in TABLE_RELATIVE_SD] for k in TABLE_RIDGES]
        print("TAPE_EXCESS_TABLE = np.array([")
        for row in table:
            print("    [" + ", ".join(f"{v:.5f}" for v in row) + "],")
        print("])")
        return
    if args.timing:
        for site in args.sites:
            slices, _ = site_slices(site, DbhConfig(), seed=args.seeds[0])
            times = {False: [], True: []}
            for _ in range(3):
                for on in (False, True):
                    t0 = time.perf_counter()
                    fit_slices(slices, DbhConfig(tape_correction=on))
                    times[on].append(time.perf_counter() - t0)
            off, on = float(np.median(times[False])), float(np.median(times[True]))
            print(f"{site}: {len(slices.tree_ids)} trees, {len(slices.points)} points: fit_slices off {off:.2f} s, "
                  f"on {on:.2f} s (x{on / off:.2f})")
        return
    config = DbhConfig(tape_correction=True)
    data = {(site, seed, kind): tree_rows(site, seed, kind, config) for seed in args.seeds for kind in KINDS for site in args.sites}
    visibility = config.bark_visibility if args.visibility is None else args.visibility
    if args.sweep:
        print("| bark_visibility | " + " | ".join(f"{k} {site} {seed}" for site, seed, k in data) + " |")
        for v in args.sweep:
            cells = [stats(corrected(r, v), r) for r in data.values()]
            print(f"| {v} | " + " | ".join(f"{bias:+.2f}/{rmse:.2f}" for _, rmse, bias in cells) + " |")
    if args.calibrate:
        grid = np.round(np.arange(0.05, 1.001, 0.025), 3)
        calib = [rows for (site, seed, kind), rows in data.items() if seed == 1 and kind == "loop"]
        spread = [float(np.var([np.mean(scored_errors(corrected(r, v), r)) for r in calib])) for v in grid]
        visibility = float(grid[int(np.argmin(spread))])
        print(f"calibrated bark_visibility {visibility} (seed-1 loop maps: least spread of the sites' biases)")
    for rows in data.values():
        rows["off"], rows["on"] = corrected(rows, None), corrected(rows, visibility)
    print(f"\nbark_visibility {visibility}; off = tape_correction False\n")
    print("| map | site | seed | trees | RMSE cm off | RMSE cm on | bias cm off | bias cm on |")
    print("|---|---|---|---|---|---|---|---|")
    for (site, seed, kind), rows in data.items():
        n, r0, b0 = stats(rows["off"], rows)
        _, r1, b1 = stats(rows["on"], rows)
        print(f"| {kind} | {site} | {seed} | {n} | {r0:.2f} | {r1:.2f} | {b0:+.2f} | {b1:+.2f} |")
    print("\nper species, seeds pooled:\n")
    print("| map | species | trees | RMSE cm off | RMSE cm on | bias cm off | bias cm on | median relief sd mm | mean excess cm |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in KINDS:
        parts = [rows for (site, seed, k), rows in data.items() if k == kind]
        merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        for name in sorted(set(merged["species"])):
            sel = merged["species"] == name
            n, r0, b0 = stats(merged["off"], merged, sel)
            _, r1, b1 = stats(merged["on"], merged, sel)
            relief = 1000 * np.sqrt(np.maximum(np.nanmedian(merged["relief"][sel & merged["ok"]]), 0.0))
            add = 100 * np.nanmean((merged["on"] - merged["off"])[sel & merged["ok"]])
            print(f"| {kind} | {name} | {n} | {r0:.2f} | {r1:.2f} | {b0:+.2f} | {b1:+.2f} | {relief:.2f} | {add:+.2f} |")
    print(f"\n{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
