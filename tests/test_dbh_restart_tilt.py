"""The A_N -> A_LLS restart of ``fit_cylinder_batch`` must not trade an upright cylinder for one leaning beyond the tilt limit.

On a smeared or doubled stem (a drifting map: three copies of the surface a few cm apart) the A_N fit keeps fewer than
half of a 12 cm sub-slice's points, so it is restarted from the A_LLS axis; a lying cylinder through the thin slab can
explain more points. ``fit_slices`` rejects such a cylinder as a branch, so keeping it lost the upright fit: on the ICP-only
demo map that was 77 of 295 sub-slice cylinders and a DBH fail rate of 31.5 % instead of 13 % (docs/slam-frontend.md).
"""

from __future__ import annotations

import numpy as np

from dbh.fit import fit_cylinder_batch

MAX_TILT_DEG = 35.0


def _smeared_slabs(n_sets: int = 100, n_points: int = 400, seed: int = 0) -> np.ndarray:
    """Sub-slices (B, M, 3) of 40-60 cm stems, 12 cm tall, each the union of three copies shifted 4-8 cm, 1.5 cm noise."""
    rng = np.random.default_rng(seed)
    P = np.zeros((n_sets, n_points, 3))
    for b in range(n_sets):
        r, off = rng.uniform(0.2, 0.3), rng.uniform(0.04, 0.08)
        theta = rng.uniform(-np.pi, np.pi, n_points)
        copy = rng.integers(0, 3, n_points)
        shift = rng.uniform(0, 2 * np.pi, 3)
        P[b, :, 0] = r * np.cos(theta) + off * np.cos(shift[copy]) + rng.normal(0, 0.015, n_points)
        P[b, :, 1] = r * np.sin(theta) + off * np.sin(shift[copy]) + rng.normal(0, 0.015, n_points)
        P[b, :, 2] = rng.uniform(-0.06, 0.06, n_points)
    return P


def _fit(P: np.ndarray, **kwargs):
    return fit_cylinder_batch(P, np.ones(P.shape[:2], bool), None, axis_method="A_N", cylinder_method="C_NLS", eps=0.02,
                              min_points=8, max_radius=1.0, rng=np.random.default_rng(1), **kwargs)


def test_restart_keeps_no_cylinder_beyond_the_tilt_limit_and_loses_no_upright_fit():
    P = _smeared_slabs()
    cos_limit = np.cos(np.radians(MAX_TILT_DEG))
    plain = _fit(P, restart_from_normals=False)
    restarted = _fit(P, restart_from_normals=True, max_tilt_deg=MAX_TILT_DEG)
    unlimited = _fit(P, restart_from_normals=True)  # the tilt limit off: the restart may lie down
    upright = lambda f: f.ok & (f.axis[:, 2] >= cos_limit)  # noqa: E731
    # the case is real: without the limit some restarts lean beyond it and replace upright A_N fits
    assert (unlimited.ok & ~upright(unlimited)).sum() >= 5
    assert upright(unlimited).sum() < upright(plain).sum()
    # with the limit: nothing tilted comes back, and every upright A_N fit survives (or is replaced by an upright one)
    assert not (restarted.ok & ~upright(restarted)).any()
    assert np.all(upright(restarted)[upright(plain)])
    # the diameters of the kept cylinders are those of the stems (40-60 cm plus the 4-8 cm smear)
    d = 2 * restarted.radius[upright(restarted)]
    assert 0.40 < np.median(d) < 0.62
