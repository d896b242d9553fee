"""Trees on a finished map, through the DBH library (``dbh``).

Automatic trunk segmentation and the configured DBH method run on the map; when
the back end has landmarks (graph mode), each tree keeps the id and
observation count of the landmark it matches (optimal one-to-one within ``LANDMARK_MATCH_M``).
"""

from __future__ import annotations

import numpy as np

from slam.types import TreeRecord

#: A map tree takes a landmark's id when their stems are closer than this, metres.
LANDMARK_MATCH_M = 0.5


def keep_landmark_ids(trees: list[TreeRecord], landmarks: list[TreeRecord]) -> list[TreeRecord]:
    """Each tree takes the id of the landmark (published tree) it matches, by an optimal one-to-one assignment
    on the horizontal distance gated at ``LANDMARK_MATCH_M``; the others get new ids past every landmark's.

    Joint, not greedy: a neighbouring or doubled stem processed first must not take the id of a stem that
    sits closer to the landmark (the id would jump to another stem).
    """
    if not landmarks or not trees:
        return trees
    from dataclasses import replace

    from dbh.evaluate import match_trees

    landmark_index, tree_index = match_trees(np.array([[t.x, t.y] for t in trees]),
                                             np.array([[lm.x, lm.y] for lm in landmarks]), LANDMARK_MATCH_M)
    matched = dict(zip(tree_index.tolist(), landmark_index.tolist()))
    out = []
    next_id = max(lm.tree_id for lm in landmarks) + 1
    for i, tree in enumerate(trees):
        if i in matched:
            lm = landmarks[matched[i]]
            out.append(replace(tree, tree_id=lm.tree_id, n_observations=lm.n_observations))
        else:
            out.append(replace(tree, tree_id=next_id))
            next_id += 1
    return out


def map_trees(map_points: np.ndarray, config) -> tuple:
    """The map's ground model (``dbh.ground.build_dtm``) and one box per automatically detected trunk."""
    from dbh.ground import build_dtm
    from dbh.segment import boxes_from_detections, detect_trunks

    points = np.asarray(map_points, np.float32)
    ground = build_dtm(points, config.dbh.ground)
    return ground, boxes_from_detections(detect_trunks(points, ground, config.dbh))


def trees_on_map(map_points: np.ndarray, config, landmarks: list[TreeRecord] | None = None, *, ground=None,
                 boxes=None, viewpoints: np.ndarray | None = None, weights: np.ndarray | None = None) -> tuple[list[TreeRecord], list]:
    """DBH library results on the map: ground model, automatic trunk detection, the default DBH method.

    ``ground`` and ``boxes`` (from ``map_trees``) are computed when not given; ``viewpoints (N, 3)``, optional,
    each map point's sensor position (m), for the fit's range-noise model (``dbh.estimate.estimate_trees``);
    ``weights (N,)``, optional, each map point's hit count (``Pipeline.map_hits``), which the fit weights by.
    Returns the trees as ``TreeRecord`` (what the service publishes) and as the library's ``TreeDbh``
    (what ``trees.csv`` holds), both with the landmark ids (graph mode) where a landmark matches.
    """
    from dataclasses import replace

    from dbh.estimate import estimate_trees

    points = np.asarray(map_points, np.float32)
    if ground is None or boxes is None:
        ground, boxes = map_trees(points, config)
    if not boxes:
        return [], []
    estimates = estimate_trees(points, boxes, ground, config.dbh, viewpoints=viewpoints, weights=weights)
    records = [TreeRecord(int(e.tree_id), float(e.x), float(e.y), float(e.z_ground), float(e.dbh_m), float(e.dbh_sigma_m), str(e.status)) for e in estimates]
    records = keep_landmark_ids(records, landmarks or [])
    estimates = [replace(e, tree_id=r.tree_id, extra={**e.extra, "n_observations": r.n_observations}) for e, r in zip(estimates, records)]
    return records, estimates
