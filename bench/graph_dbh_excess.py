"""Where a variant's DBH error exceeds the truth-pose map's: the stems seen on both passes of a loop, or the others.

Reads the ``--json`` rows of ``bench/graph_eval.py`` (their ``per_tree`` errors) and, per site, compares a variant
with the ``truth poses`` row on the trees both matched: RMSE of each, and the excess mean square error
(variant's squared error minus the truth map's, cm^2) of the trees with a ``doubling_shift`` (seen on the first and
on the last pass) against the others, with each group's share of the total excess. Failures (|error| > 20 cm on
either map, as ``dbh.evaluate`` leaves them out of RMSE) are left out. With several files (seeds, sites), a last
row pools their trees: one stem that one map fits badly moves a single run's RMSE by more than the variants differ.

    .venv/bin/python bench/graph_dbh_excess.py /tmp/young.json [/tmp/young-s2.json ...] [--variant default]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

FAILURE_CM = 20.0
"""An error larger than this (cm) is a failure, left out (``dbh.evaluate``'s rule)."""


def common_trees(errors: dict, truth_errors: dict) -> list:
    """The trees (keys) that both maps score: a finite error (cm) on each, neither a failure (``FAILURE_CM``)."""
    return [k for k in errors if k in truth_errors and np.isfinite(errors[k]) and np.isfinite(truth_errors[k])
            and max(abs(errors[k]), abs(truth_errors[k])) <= FAILURE_CM]


def excess_by_pass(rows: list[dict], variant: str) -> dict:
    """The comparison above for one site's rows (a variant and ``truth poses``)."""
    by_name = {r["variant"]: r for r in rows}
    if variant not in by_name or "truth poses" not in by_name:
        raise SystemExit(f"the rows need the variants {variant!r} and 'truth poses' (have {sorted(by_name)})")
    est, ref = by_name[variant]["per_tree"], by_name["truth poses"]["per_tree"]
    common = sorted(common_trees({k: v["error_cm"] for k, v in est.items()}, {k: v["error_cm"] for k, v in ref.items()}), key=int)
    e = np.array([est[k]["error_cm"] for k in common])
    t = np.array([ref[k]["error_cm"] for k in common])
    both = np.array([est[k].get("doubling_shift_cm") is not None for k in common])
    excess = e**2 - t**2
    total = excess.sum()
    return {"trees": len(common), "errors_cm": e, "truth_errors_cm": t, "rmse_cm": float(np.sqrt(np.mean(e**2))), "truth_rmse_cm": float(np.sqrt(np.mean(t**2))),
            "both_passes": int(both.sum()), "excess_both_cm2": float(excess[both].mean()) if both.any() else float("nan"),
            "excess_others_cm2": float(excess[~both].mean()) if (~both).any() else float("nan"),
            "share_both_percent": float(100 * excess[both].sum() / total) if total else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", nargs="+", help="graph_eval --json files")
    parser.add_argument("--variant", default="default")
    args = parser.parse_args()
    print("| file | site | trees | RMSE variant / truth map (cm) | ratio | both passes: trees, excess (cm^2) | others: excess (cm^2) "
          "| share of the excess on both-pass trees |")
    print("|---|---|---|---|---|---|---|---|")
    pooled: list[tuple[np.ndarray, np.ndarray]] = []
    for path in args.json:
        rows = json.load(open(path))
        for site in dict.fromkeys(r["site"] for r in rows):
            x = excess_by_pass([r for r in rows if r["site"] == site], args.variant)
            pooled.append((x["errors_cm"], x["truth_errors_cm"]))
            print(f"| {path} | {site} | {x['trees']} | {x['rmse_cm']:.3f} / {x['truth_rmse_cm']:.3f} | "
                  f"{x['rmse_cm'] / x['truth_rmse_cm']:.2f} | {x['both_passes']}, "
                  f"{x['excess_both_cm2']:+.3f} | {x['excess_others_cm2']:+.3f} | {x['share_both_percent']:.0f} % |")
    if len(pooled) > 1:
        e, t = (np.concatenate(parts) for parts in zip(*pooled))
        rmse, truth = float(np.sqrt(np.mean(e**2))), float(np.sqrt(np.mean(t**2)))
        print(f"| pooled | | {len(e)} | {rmse:.3f} / {truth:.3f} | {rmse / truth:.2f} | | | |")


if __name__ == "__main__":
    main()
