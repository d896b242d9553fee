"""Trees on a finished map, through the DBH engineer's library (``dbh``).

Automatic trunk segmentation and the default DBH method run on the map; when
the back end has landmarks (graph mode), each tree keeps the id and
observation count of the nearest landmark within ``LANDMARK_MATCH_M``.
"""

from __future__ import annotations

import logging

import numpy as np

from slam.types import TreeRecord

log = logging.getLogger(__name__)

#: A map tree takes a landmark's id when their stems are closer than this, metres.
LANDMARK_MATCH_M = 0.5


def _keep_landmark_ids(trees: list[TreeRecord], landmarks: list[TreeRecord]) -> list[TreeRecord]:
    if not landmarks or not trees:
        return trees
    from dataclasses import replace

    from scipy.spatial import cKDTree

    lm_xy = np.array([[lm.x, lm.y] for lm in landmarks])
    dist, idx = cKDTree(lm_xy).query(np.array([[t.x, t.y] for t in trees]))
    taken: set[int] = set()
    out = []
    next_id = max(lm.tree_id for lm in landmarks) + 1
    for tree, d, i in zip(trees, dist, idx):
        if d <= LANDMARK_MATCH_M and int(i) not in taken:
            taken.add(int(i))
            out.append(replace(tree, tree_id=landmarks[i].tree_id, n_observations=landmarks[i].n_observations))
        else:
            out.append(replace(tree, tree_id=next_id))
            next_id += 1
    return out


def trees_on_map(map_points: np.ndarray, config, landmarks: list[TreeRecord] | None = None) -> list[TreeRecord]:
    """DBH library results on the map (automatic segmentation), keeping landmark ids where they exist."""
    try:
        from dbh.api import trees_from_map  # type: ignore[import-not-found]
    except ImportError:
        log.warning("the DBH library (dbh.api.trees_from_map) is not available: no trees estimated")
        return []
    trees = trees_from_map(np.asarray(map_points, np.float32), config.dbh)
    return _keep_landmark_ids(list(trees), landmarks or [])
