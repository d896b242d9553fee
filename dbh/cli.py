"""``treeslam dbh`` and ``treeslam evaluate-dbh``: thin commands over the DBH library."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def dbh(
    map_path: Path = typer.Option(..., "--map", help="Map point cloud: PLY, PCD, LAS/LAZ or XYZ text."),
    out: Path = typer.Option(..., "--out", help="Output trees.csv (its effective config is written beside it)."),
    boxes: Optional[Path] = typer.Option(None, "--boxes", help="CSV tree_id,xmin,ymin,zmin,xmax,ymax,zmax; without it trunks are detected automatically."),
    height_normalized: bool = typer.Option(False, "--height-normalized", help="z already is the height above ground (no DTM)."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML config (its dbh: section is used)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Estimate the DBH of every tree in a map and write trees.csv."""
    import logging
    import time

    from dbh.estimate import estimate_trees
    from dbh.ground import GroundModel, build_dtm
    from dbh.io import read_boxes, read_map, write_trees_csv
    from dbh.segment import boxes_from_detections, detect_trunks
    from treeslam.config import dump_config, load_config
    from treeslam.errors import OutputExistsError
    from treeslam.progress import progress_bar

    log = logging.getLogger("dbh.cli")
    out = Path(out)
    if out.exists() and not force:
        raise OutputExistsError(f"{out} exists; choose another --out or pass --force to overwrite")
    cfg = load_config(config)
    started = time.perf_counter()
    cloud = read_map(map_path)
    if cloud.n_dropped:
        typer.echo(f"dropped {cloud.n_dropped} non-finite points from {map_path}", err=True)
    ground = GroundModel.flat_ground(0.0) if height_normalized else build_dtm(cloud.points, cfg.dbh.ground)
    if boxes is not None:
        tree_boxes = read_boxes(boxes)
        source = f"{len(tree_boxes)} boxes"
    else:
        detections = detect_trunks(cloud.points, ground, cfg.dbh)
        tree_boxes = boxes_from_detections(detections)
        source = f"{len(tree_boxes)} detected trunks"
    log.info("%s in %d points", source, len(cloud.points))
    with progress_bar("dbh", unit="cyl", enabled=not quiet and len(tree_boxes) > 0) as on_progress:
        trees = estimate_trees(cloud.points, tree_boxes, ground, cfg.dbh, on_progress=on_progress, weights=cloud.weights)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_trees_csv(out, trees)
    dump_config(cfg, out.parent, name=f"{out.stem}.config.yaml")
    counts: dict[str, int] = {}
    for t in trees:
        counts[t.status] = counts.get(t.status, 0) + 1
    shown = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    typer.echo(f"{out}: {len(trees)} trees from {source} ({shown}) in {time.perf_counter() - started:.1f} s")


def evaluate_dbh(
    trees_csv: Path = typer.Argument(..., help="trees.csv to evaluate."),
    truth: Path = typer.Option(..., "--truth", help="Ground truth truth/trees.csv."),
    trajectory: Optional[Path] = typer.Option(None, "--trajectory", help="TUM trajectory for the minimal observation distance."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Folder for PNG figures."),
    gate: float = typer.Option(0.5, "--gate", help="Matching gate, metres."),
    max_distance: Optional[float] = typer.Option(None, "--max-distance", help="Only trees observed closer than this (needs --trajectory), metres."),
    min_dbh: float = typer.Option(0.0, "--min-dbh", help="Only true trees at least this thick, metres."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the figures as JSON."),
) -> None:
    """Compare trees.csv with the truth: RMSE, bias, fail rate, precision, recall (the paper's way)."""
    import json

    import numpy as np

    from dbh.evaluate import error_by_distance, evaluate_dbh as run_evaluation, write_plots
    from dbh.io import read_trees_csv, read_truth_csv
    from treeslam.errors import InputError
    from treeslam.tum import read_tum

    if gate <= 0:
        raise InputError(f"--gate must be positive, got {gate}")
    if max_distance is not None and trajectory is None:
        raise InputError("--max-distance needs --trajectory")
    est = read_trees_csv(trees_csv)
    tru = read_truth_csv(truth)
    traj = read_tum(trajectory)[1][:, :3, 3] if trajectory is not None else None
    truth_x = tru["x_bh"] if "x_bh" in tru else tru["x"]
    truth_y = tru["y_bh"] if "y_bh" in tru else tru["y"]
    sigma = est["dbh_sigma_m"] if "dbh_sigma_m" in est else None
    result = run_evaluation(
        np.column_stack([est["x"], est["y"]]), est["dbh_m"], est["status"],
        np.column_stack([truth_x, truth_y]), tru["dbh_m"], estimate_sigma=sigma, trajectory_xyz=traj,
        gate_m=gate, max_distance_m=max_distance, min_dbh_m=min_dbh,
    )
    s = result.summary()
    typer.echo(f"trees: {s['n_estimates']} estimated, {s['n_truth']} true, {s['n_matched']} matched within {gate} m")
    typer.echo(f"RMSE {s['rmse_cm']:.2f} cm  bias {s['bias_cm']:+.2f} cm  fail rate {s['fail_rate_percent']:.2f} % ({s['n_failed']} failed)")
    typer.echo(f"detection precision {s['precision']:.3f}  recall {s['recall']:.3f}  |error| <= 1 sigma: {100 * s['coverage_1sigma']:.1f} %")
    rows = error_by_distance(result) if traj is not None else []
    for r in rows:
        typer.echo(f"  {r['from_m']:>4.0f}-{r['to_m']:<4.0f} m: n {r['n']:4d} ok {r['n_ok']:4d}  RMSE {r['rmse_cm']:6.2f} cm  bias {r['bias_cm']:+6.2f} cm  IQR {r['iqr_cm']:5.2f} cm")
    if plots is not None:
        for path in write_plots(result, plots):
            typer.echo(f"wrote {path}")
    if json_out is not None:
        json_out.write_text(json.dumps({**s, "by_distance": rows}, indent=2))
