"""``bench/stem_alignment_eval.py``'s tree-by-tree comparison of two maps' doubling (``paired_difference``): a known
offset is found inside its interval, no offset leaves zero inside it, and trees that only one map holds are left out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import load_bench_script


@pytest.fixture(scope="module")
def evaluation():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # its own imports (graph_eval, ...)
    try:
        return load_bench_script("stem_alignment_eval")
    finally:
        sys.path.pop(0)


def test_a_known_offset_is_inside_the_interval_and_zero_is_not(evaluation):
    rng = np.random.default_rng(3)
    reference = {t: float(v) for t, v in enumerate(rng.uniform(0.2, 1.0, 40))}
    shifted = {t: v + 0.3 + float(rng.normal(0, 0.05)) for t, v in reference.items()}
    found = evaluation.paired_difference(shifted, reference)
    assert found["n"] == 40
    assert abs(found["median_cm"] - 0.3) < 0.03
    low, high = found["ci95_cm"]
    assert low < 0.3 < high and low > 0.2  # zero is far outside; the interval is the scatter's, not the spread's


def test_no_offset_keeps_zero_inside_and_only_common_trees_count(evaluation):
    rng = np.random.default_rng(4)
    reference = {t: float(v) for t, v in enumerate(rng.uniform(0.2, 1.0, 30))}
    noisy = {t: v + float(rng.normal(0, 0.1)) for t, v in reference.items() if t % 3}  # a third of the trees missing
    noisy[99] = 5.0  # a tree the reference does not hold: ignored
    found = evaluation.paired_difference(noisy, reference)
    assert found["n"] == 20
    low, high = found["ci95_cm"]
    assert low < 0.0 < high
    assert evaluation.paired_difference({1: 0.5}, {2: 0.5}) is None
