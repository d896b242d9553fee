"""Reproduce the paper's DBH table on simulated maps built from ground-truth poses.

    nice -n 10 .venv/bin/python bench/dbh_table.py [--sites young mixed mature maple] [--out docs/dbh-methods.md]

Every site's loop is simulated and every 5th scan placed with its exact pose
(``bench/dbh_data.py``, cached under ``runs/cache/``), so only DBH estimation
is measured. Boxes come from the truth (the paper's manual boxes: the stem at
breast height +/- its radius + 0.25 m, so branches and noise are inside), and
as in the paper only trees observed closer than 10 m are scored (here also
DBH >= 10 cm: the merchantable stems). The slices (1.3 m +/- 0.30 m above the
DTM) are cut once per site and cached; every hyperparameter set refits them:
normals depend only on q, sub-slices only on h and n_cyls, and V_median /
V_mean are two votes over the same cylinders.

Methods: A_LLS, A_N, A_LLS+C_NLS, A_N+C_NLS, A_LLS+C_NLSN, A_N+C_NLSN (all
with Hyper and RANSAC), each voted with V_median and V_mean, over
q in {15,20,25}, n_cyls in 1..5, h in {20..60} cm, eps in {1,2,3} cm. Prints
the table in the paper's format, the per-site breakdown of each method's best
setting, the default method's sigma coverage, and how long the grid took.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dbh_data import CACHE, SITES, load_site  # noqa: E402

from dbh.config import DbhConfig  # noqa: E402
from dbh.estimate import TreeBox, TreeSlices, fit_slices, select_slices  # noqa: E402
from dbh.evaluate import min_observation_distance  # noqa: E402
from dbh.ground import build_dtm  # noqa: E402

METHODS = {
    "A_LLS": ("A_LLS", "none"),
    "A_N": ("A_N", "none"),
    "A_LLS + C_NLS": ("A_LLS", "C_NLS"),
    "A_N + C_NLS": ("A_N", "C_NLS"),
    "A_LLS + C_NLSN": ("A_LLS", "C_NLSN"),
    "A_N + C_NLSN": ("A_N", "C_NLSN"),
}
PAPER = {  # RMSE cm, bias cm, fail %, q, n_cyls, h cm, eps cm (V_median)
    "A_LLS": (5.08, -0.95, 11.41, 25, 1, 20, 3),
    "A_N": (4.41, 0.72, 13.61, None, 3, 60, 3),
    "A_LLS + C_NLS": (3.76, -0.62, 6.23, 25, 5, 60, 2),
    "A_N + C_NLS": (3.45, -0.41, 6.46, None, 5, 60, 2),
    "A_LLS + C_NLSN": (3.86, -0.18, 6.54, 25, 3, 40, 2),
    "A_N + C_NLSN": (3.66, 0.00, 7.53, 20, 5, 50, 1),
}
Q_VALUES = (15, 20, 25)
N_CYLS = (1, 2, 3, 4, 5)
H_VALUES = (0.20, 0.30, 0.40, 0.50, 0.60)
EPS_VALUES = (0.01, 0.02, 0.03)
MAX_DISTANCE_M = 10.0
MIN_DBH_M = 0.10
BOX_MARGIN_M = 0.25
MAX_TREES_PER_SITE = 60
"""Scored trees per site (a seeded sample when a site has more): keeps the full grid within minutes."""
MAX_SLICE_POINTS = 2000
"""Points kept per tree's 60 cm slice (seeded thinning): the simulated maps are denser than mobile lidar."""


NOTES = """
## How the methods are implemented (dbh/fit.py, dbh/estimate.py)

* **Slice**: points of the box between breast height - h/2 and + h/2, breast height = 1.3 m above the raster
  DTM (`dbh/ground.py`: 1 m cells, low percentile + the median of the lowest 10 cm layer, slope-corrected second
  pass, 5x5 median outlier rejection, linear hole filling) at the box centre. The slice is cut into n_cyls
  equal vertical sub-slices; every sub-slice of every tree is fitted in one padded numpy batch.
* **Normals**: PCA of the q nearest neighbours within the tree's slice (one KD-tree for all trees).
* **Axis**: A_N = vertical; A_LLS = eigenvector of the smallest eigenvalue of N^T N (= third right singular
  vector of the normals matrix), pointing up.
* **Circle**: Hyper (Al-Sharadqah & Chernov 2009) in Chernov's SVD form (agrees with circle-fit's `hyperSVD`
  to 1e-13); Pratt and Taubin are also available (`dbh.circle`).
* **RANSAC** with tolerance eps: three-point circles, scored on up to 64 random points of the sub-slice as
  inliers minus points well inside the circle (a trunk is opaque), drawn from the vertically continuous points
  (columns occupied through most of the slice) when there are at least 10; then Hyper on the inliers, one
  consensus refresh, Hyper again.
* **C_NLS / C_NLSN**: Levenberg-Marquardt on the geometric distance |(p - c) x a| - r (plus sum (n . a)^2 for
  C_NLSN), started from the axis and the Hyper circle, in an unconstrained 5-parameter local chart (axis tilt
  u, v; axis point s, t in the plane orthogonal to the axis; r) re-centred at every step. This has the
  degrees of freedom of Lukacs et al.'s unconstrained parametrisation but is not their (rho, phi, theta,
  alpha, k) form. After convergence the inliers are re-selected around the 3D cylinder and it is refitted
  (a tilted stem seen along a vertical first guess keeps only a band of inliers otherwise).
* **Range-noise correction (ours, `dbh.noise_correction`, on by default)**: the geometric fit is biased when the noise
  runs along the lidar's rays rather than the normals (a one-sided stem comes out about 2 sigma^2 / r thin in radius);
  C_NLS / C_NLSN then solve the bias-corrected score from the geometric solution (`dbh.fit.debias_cylinders`), with the
  rays from per-point viewpoints when given, else placed from the arc the sub-slice covers; see "Range noise along
  the rays" below.
* **Point weights (ours, optional: `estimate_trees(..., weights=(N,))`, a PLY map's `hits` property)**: a thinned
  map's point stands for every return that fell in its voxel; with weights the Hyper moments, C_NLS / C_NLSN
  residuals and the range-noise correction count a point of weight k as k points (tested against the points
  repeated), and the consensus refreshes re-centre RANSAC's window on the weighted fit; RANSAC, the shell thickness
  and the plausibility tests count points. Without weights every result is bit-for-bit the unweighted library's.
  Why treeslam's map needs it: see `docs/slam-graph.md`, "Hit counts per map voxel".
* **Voting**: V_median / V_mean of the sub-slice diameters.
* **Plausibility (ours, not the paper's)**: a cylinder is rejected when it leans more than 35 deg, when more than
  a quarter of its inliers' count lies well inside it, or when its diameter exceeds 2 m; a tree is fit_failed
  when fewer than half of its sub-slices give a cylinder or when they disagree (robust spread > 25 %).
* **dbh_sigma_m**: sqrt(stat^2 + model^2 + shape^2 + map^2): the sub-slice spread with Student's t and the fits'
  own errors, 0.3 x the RMS residual, the out-of-roundness a partial arc cannot see, and the shell thickness beyond
  the sensor's (map error); see "dbh_sigma_m: the model" below.

## Provenance

The figures above come from one run of the bench command on a clean clone of main efcd90c, 15 Dec 2026 09:37-11:09 UTC,
with the slices re-cut by the current DTM from the cached truth-pose maps; other jobs shared the 2 cores (load 4-9), so the
grid's 5464 s (5.2 s per batched fit of the 240 trees) is a loaded figure (the first landing's grid, on older code at a
similar load, took 3114 s). The DBH library (`dbh/`) has not changed since. Rerunning the bench command regenerates this
page with the current code (`--quick`, a reduced grid, for a smoke run).

## Reading the table

* The simulated maps are perfectly localised and the simulator's range noise is small, so errors are about ten
  times below the paper's (real ICP maps with localisation drift, bark roughness, wind). The ranking of the
  methods agrees with the paper: A_N + C_NLS has the lowest RMSE (0.35 cm with V_median, 0.34 with V_mean),
  plain A_LLS the highest (0.66 / 0.72), and C_NLS/C_NLSN beat the circle-only methods.
* All methods share a small negative bias (-0.19 to -0.54 cm): the truth is the tape DBH (convex-hull perimeter
  of the stem mesh / pi), which runs over the ridges of the surface, while least-squares fits run through it.
  The `model_error_ratio` term of dbh_sigma_m stands for this (it widens sigma; it does not remove the bias).
* V_median beats V_mean for the A_LLS methods (0.66 vs 0.72, 0.40 vs 0.41, 0.43 vs 0.51 cm, with fewer failures:
  0.83 against 9.17 % for A_LLS + C_NLS), ties for A_N + C_NLSN (0.41), and is a hair worse for A_N (0.52 vs 0.51 cm)
  and A_N + C_NLS (0.35 vs 0.34 cm). As in the paper, V_mean's best setting is n_cyls = 1 for the A_LLS methods
  (and A_N + C_NLSN), but not for A_N and A_N + C_NLS (4 and 3).
* The paper's best setting (A_N + C_NLS, h 60 cm, n_cyls 5, eps 2 cm, our default) gives 0.41 / -0.29 cm here, close
  to the grid's best for that method (0.35 / -0.19 cm at n_cyls 2, eps 3 cm), and 70.0 % of its errors fall within
  1 sigma (97.5 % within 2).

## dbh_sigma_m: the model, its calibration, and its coverage (issue 3)

`sigma^2 = stat^2 + model^2 + shape^2 + map^2` (`dbh.estimate._vote`), four independent error sources:

* **stat** = f sqrt((t_{k-1}^2 s_d^2 + s_fit^2) / k): the vote's statistical error over the k sub-slices that gave a
  cylinder; s_d the standard deviation of their diameters, s_fit the RMS of each Levenberg-Marquardt fit's own standard
  error (s^2 (J^T J)^-1, which already grows on a short arc), t_{k-1} Student's t at 84.13 % with k - 1 degrees of freedom
  (s_d is itself estimated from k values: 1.84 for k = 2, 1.14 for k = 5), f = 1.2533 for V_median.
* **model** = `model_error_ratio` (0.3) x the median RMS residual: a least-squares fit runs through the bark's relief, a
  tape rides on its ridges; the same at every height, so voting does not average it.
* **shape** = `out_of_roundness` (0.0175) x DBH x the median `dbh.fit.roundness_sensitivity`: an oval (n = 2) or lobed
  (n = 3) stem seen over part of its circumference is measured rounder or flatter than its mean. The sensitivity is the
  constant term of the least-squares regression of cos(n (theta - phi)) on (1, cos theta, sin theta) over the angles of the
  fit's inliers, RMS over the phase phi: 0 for a stem seen all around, 1.0 (n = 2) on a 180-degree arc, 1.8 on a
  90-degree arc (a real C_NLS fit of 3 %-oval stems gives 0.98 and 1.80: `tests/test_dbh_sigma.py`).
* **map** = sqrt(max(shell^2 - `surface_noise_m`^2, 0)): the shell thickness (`dbh.fit.shell_thickness`, 1.4826 x the
  median |radial residual| of every point within 3 eps of the cylinder, not truncated by RANSAC's eps) beyond what the
  sensor gives a well-registered stem (0.015 m: 13.5-15.3 mm, 10th-90th percentile, on the seed-1 truth-pose maps) is
  evidence of map error, a smeared or doubled stem; a surface displaced by delta moves the diameter by about delta
  (ratio 1, fixed by that argument, not fitted). SLAM maps of 30 s drives have 19-30 mm shells.

Calibration: `model_error_ratio` and `out_of_roundness` by Gaussian maximum likelihood (every map weighted alike) on
seed 1 (the four truth-pose loops, the four 30 s truth-pose drives and the mature seed-1 SLAM map), `surface_noise_m`
from the seed-1 truth-pose shells. Held out: seed 2 (eight truth-pose maps) and a SLAM map of another site and seed
(mixed, seed 2). Command: `nice -n 10 .venv/bin/python bench/dbh_sigma.py` (maps built once, about 10 minutes, then
cached under `runs/cache/`; a rerun takes about a minute). "Before" is the same benchmark on the code of commit 6c4b784
(sigma = f sqrt((s_d^2 + s_fit^2) / k) combined with 0.3 x RMS), on the same maps.

| split | map | site | seed | trees | RMSE cm | bias cm | within 1 sigma before -> after | within 2 sigma before -> after | median abs(error)/sigma before -> after |
|---|---|---|---|---|---|---|---|---|---|
| held out | truth poses, loop | young | 2 | 60 | 0.26 | -0.15 | 88 -> 92 % | 100 -> 100 % | 0.48 -> 0.40 |
| held out | truth poses, loop | mixed | 2 | 60 | 0.42 | -0.31 | 68 -> 80 % | 93 -> 97 % | 0.74 -> 0.60 |
| held out | truth poses, loop | mature | 2 | 60 | 0.38 | -0.29 | 65 -> 80 % | 98 -> 100 % | 0.83 -> 0.62 |
| held out | truth poses, loop | maple | 2 | 60 | 0.72 | -0.64 | 25 -> 43 % | 65 -> 90 % | 1.68 -> 1.12 |
| held out | truth poses, 30 s | young | 2 | 64 | 1.01 | -0.78 | 44 -> 52 % | 79 -> 91 % | 1.30 -> 0.99 |
| held out | truth poses, 30 s | mixed | 2 | 40 | 0.92 | -0.75 | 34 -> 52 % | 71 -> 92 % | 1.35 -> 0.88 |
| held out | truth poses, 30 s | mature | 2 | 37 | 0.65 | -0.40 | 57 -> 78 % | 84 -> 100 % | 0.69 -> 0.42 |
| held out | truth poses, 30 s | maple | 2 | 68 | 1.02 | -0.82 | 22 -> 53 % | 59 -> 93 % | 1.78 -> 0.94 |
| held out | SLAM (graph), 30 s at 1 m/s | mixed | 2 | 37 | 1.19 | -0.98 | 38 -> 86 % | 65 -> 100 % | 1.30 -> 0.55 |
| calibration | SLAM (graph), 30 s at 1 m/s | mature | 1 | 33 | 1.82 | -1.56 | 16 -> 70 % | 47 -> 100 % | 2.16 -> 0.65 |

Pooled, held out: truth-pose loops 61.7 -> 73.8 % within 1 sigma (89.2 -> 96.7 % within 2); truth-pose 30 s drives
37.3 -> 56.9 % (71.8 -> 93.3 %); SLAM 37.8 -> 86.5 % (64.9 -> 100 %). Calibration split (seed 1): loops 60.8 -> 72.1 %
(92.1 -> 97.5 %), 30 s drives 36.7 -> 56.9 % (69.3 -> 92.7 %), SLAM 15.6 -> 69.7 % (46.9 -> 100 %). ("After" includes
the A_N restart below, which moves a few trees by a few mm; the SLAM before/after trees counts differ by one where it
turned a refused tree into an ok one, or the reverse.) A Gaussian gives
68.3 % / 95.4 % / 0.674.

(The table and the paragraph below predate the range-noise correction; its figures, and the new coverage, are in
"Range noise along the rays" at the end of this page.) What sigma still does not see: a **bias** that no per-tree observable reveals. On maple (rough bark: 3.5-6 mm relief
against 0.8 mm for fir) the fit sits 0.55-0.64 cm under the tape on full loops, and on one-sided 30 s drives every
site sits -0.4 to -0.9 cm (-4 to -5 % of the DBH) under it; it is not the DTM (within +0.2 to +0.8 cm of the truth
at the stems on those drives). A mean error is not a standard deviation: those rows stay under 68 % (43-53 %) even
though 2 sigma covers about 90 %. An angular-bin estimate of the bark relief from the residuals did not separate maple
from fir under the simulator's 2 cm range noise, so it is not in the model. The regression test
(`tests/test_dbh_sigma.py`, a 20 s young drive, seed 3) asserts 55-85 % within 1 sigma and >= 93 % within 2 sigma:
71 % / 98 % today, 60 % / 90 % with the old sigma.

**Coverage today, and why sigma errs wide on SLAM maps** (15 Dec 10:23-10:33 UTC, load 6-7, clean clone of main efcd90c:
`nice -n 10 .venv/bin/python bench/dbh_sigma.py`, its SLAM maps re-made by today's `treeslam map` and scored weighted by their
hit counts; then `nice -n 10 .venv/bin/python bench/dbh_sigma_map.py`). Within 1 / 2 sigma, calibration seed / held out:
truth-pose loops 68.3 / 70.4 % and 97.5 / 95.0 %; one-sided 30 s truth-pose drives 67.9 / 63.6 % and 94.0 / 94.2 %; SLAM maps
(graph mode, 30 s at 1 m/s) 90.9 % (mature seed 1, 33 trees, RMSE 0.58 cm) / 95.0 % (mixed seed 2, 40 trees, RMSE 0.64 cm)
and 100 / 100 %. So on truth-pose maps sigma is calibrated, and on the graph's maps it is about twice too wide (median 1.24 /
1.39 cm): those maps became three times more accurate after the calibration (mature seed 1: RMSE 1.82 -> 0.58 cm), but
their stems' shells stayed 1.1-1.2 cm beyond the sensor's, and the map term reads that as error. `bench/dbh_sigma_map.py`
splits each sigma into the map term and the rest, on the graph maps and on ICP-only maps of the same bags:

| map | split | trees | RMSE cm | median rest cm | median map term cm | corr(abs error, map term) | within 1 / 2 sigma, ratio 1 | same, ratio 0.42 |
|---|---|---|---|---|---|---|---|---|
| mature seed 1, graph | calibration | 33 | 0.58 | 0.48 | 1.11 | -0.09 | 91 / 100 % | 85 / 100 % |
| mature seed 1, icp | calibration | 31 | 1.32 | 0.54 | 1.85 | -0.29 | 81 / 100 % | 58 / 84 % |
| mixed seed 2, graph | held out | 40 | 0.64 | 0.52 | 1.18 | -0.14 | 95 / 100 % | 78 / 100 % |
| mixed seed 2, icp | held out | 38 | 1.08 | 0.56 | 1.45 | -0.33 | 82 / 100 % | 53 / 84 % |

Per tree the shell does not predict the error (the correlations are negative); it tells a worse map from a better one.
The ratio of maximum likelihood on the calibration maps (0.42 instead of 1) would bring the graph's maps to 78-85 %
but leave the ICP-only maps at 53-58 % within 1 sigma, whose errors are mostly a shared bias that no per-tree sigma can
see. The ratio stays 1 (`dbh.estimate.MAP_ERROR_RATIO`): on SLAM maps sigma errs wide, not narrow. A map term that
follows the error per tree needs a per-tree observable of misregistration (a doubled surface rather than a thick one);
not built.

## Cylinder fits against the Cramer-Rao bound (issue 3's 90-360 degree check)

`tests/test_dbh_fit.py::test_cylinder_fits_reach_the_cramer_rao_bound` computes the bound for the exact geometry (radius
0.15 m, 500 points uniform over the arc and over 0.6 m of height, Gaussian noise 5 mm; the five-parameter model of
C_NLS, residual derivatives (z cos, z sin, cos, sin, 1); Fisher information n / sigma^2 E[J J^T]) and asserts, on 150
cylinders tilted 0-15 degrees per arc, that C_NLS from the A_LLS and from the A_N axis is within 0.85-1.2x of it,
|bias| < 1 mm, < 2 mm RMS where the bound is under 2 mm, and that the fit's own standard error covers about 68 %
(A_N at 90 degrees: at most 3 % of the fits more than 5 bounds off or refused, left out of the RMS). The bound is above 2 mm on 90 and
120 degree arcs (4.60 and 2.49 mm): no unbiased fit can hold one such fit to 2 mm there, so issue 3's "under 2 mm"
is met (in RMS) on 180-360 degree arcs only, and on 90-120 degree arcs by efficiency. From
`nice -n 10 .venv/bin/python bench/dbh_crb.py` (200 trials per arc, seed 1; A_N with the A_LLS restart of `fit_slices`):

| arc (deg) | CRB of the diameter (mm) | method | RMS error (mm) | RMS / CRB | bias (mm) | fits > 5 CRB off |
|---|---|---|---|---|---|---|
| 90 | 4.60 | A_LLS + C_NLS | 5.01 | 1.09 | +0.38 | 0 of 200 |
| 90 | 4.60 | A_N + C_NLS | 5.28 | 1.15 | +0.68 | 4 of 200 |
| 120 | 2.49 | A_LLS + C_NLS | 2.48 | 1.00 | +0.15 | 0 of 200 |
| 120 | 2.49 | A_N + C_NLS | 2.51 | 1.01 | +0.19 | 0 of 200 |
| 180 | 1.03 | A_LLS + C_NLS | 1.06 | 1.03 | +0.25 | 0 of 200 |
| 180 | 1.03 | A_N + C_NLS | 1.06 | 1.04 | +0.24 | 0 of 200 |
| 270 | 0.51 | A_LLS + C_NLS | 0.51 | 1.01 | +0.15 | 0 of 200 |
| 270 | 0.51 | A_N + C_NLS | 0.52 | 1.03 | +0.14 | 0 of 200 |
| 360 | 0.45 | A_LLS + C_NLS | 0.47 | 1.05 | +0.17 | 0 of 200 |
| 360 | 0.45 | A_N + C_NLS | 0.47 | 1.05 | +0.16 | 0 of 200 |

A_N + C_NLS (the default) starts from a vertical axis: on a 0.6 m tall, 7-15 degree tilted cylinder seen over 90-120
degrees the vertical projection smears the arc by up to 15 cm, RANSAC keeps a band and the fit converges to a thin wrong
cylinder (about -18 cm). Without a restart that happened in 18 and 6 of 200 fits on 90 and 120 degree arcs. `fit_slices`
now passes `restart_from_normals`: a fit that keeps fewer than half of its set's points (`dbh.fit.RETRY_SHARE`) is refitted
from the A_LLS axis (normals computed for those sets only) and the cylinder with clearly more inliers is kept: 4 and 0 of
200 (0.5 rather than 0.6 keeps the cost within noise: 6.81 s against 6.58 s for the 240 truth-pose trees, load 6).
Trunk detection (`dbh/segment.py`) does not use the restart. The 12 cm sub-slices of the default (n_cyls 5, h 60 cm)
smear a 6-degree lean by 1.3 cm only; on the simulated maps the restart moved RMSE and bias by at most 0.03 cm per
site (`bench/dbh_sigma.py`, with and without it).

## Range noise along the rays: the one-sided bias and its correction

**Mechanism.** A lidar's range error lies along the ray, not along the surface normal. Where a ray meets a stem
at incidence phi, a range error delta moves the point by delta cos(phi) radially and delta sin(phi) tangentially;
near a silhouette (phi -> 90 deg) it is almost all tangential. The geometric fit solves sum d_i grad d_i = 0
(d_i the radial residual), and at the true cylinder that score no longer has zero mean: a tangential displacement
puts a point delta^2 sin^2(phi) / 2r outside the surface, and the tangential-radial coupling (the derivative of the
normal with the position, times sigma^2 cos(phi) sin(phi)) pulls the centre toward the sensor. On a full circle the
two effects average out; on a half arc the centre and the radius are strongly correlated and both come out as a
too-small radius, about -2.2 sigma^2 / r (second order in sigma / r, so independent of the number of points: a
consistency error, not a small-sample one). It is not the outlier rejection (wider eps makes it worse: less
trimming, more of the untrimmed bias) and not the tilt freedom (the circle-only fit has it too).

**Controlled experiment** (`nice -n 10 .venv/bin/python bench/dbh_raynoise.py`, exact half cylinders seen from 6 m,
100 sets of 600 points, no trimming; the same Gaussian noise along the rays, along the normals, or isotropic;
mean radius error, mm):

| noise | r cm | sigma cm | predicted | geometric fit | corrected, viewpoints | corrected, arc | corrected, arc, sigma estimated |
|---|---|---|---|---|---|---|---|
| rays | 8 | 0.5 | -0.69 | -0.67 | +0.13 | +0.13 | +0.13 |
| rays | 8 | 1.0 | -2.75 | -2.99 | +0.04 | +0.08 | +0.05 |
| rays | 8 | 2.0 | -11.00 | -10.08 | +1.96 | +3.66 | +3.77 |
| rays | 15 | 0.5 | -0.37 | -0.46 | -0.02 | -0.01 | -0.02 |
| rays | 15 | 1.0 | -1.47 | -1.72 | -0.00 | +0.02 | -0.02 |
| rays | 15 | 2.0 | -5.87 | -6.05 | +0.65 | +0.78 | +0.73 |
| normals | 15 | 1.0 | | +0.30 | +2.25 | +2.28 | +3.27 |
| normals | 15 | 2.0 | | +0.58 | +11.24 | +11.36 | +17.67 |
| isotropic | 15 | 1.0 | | +0.24 | +2.12 | +2.14 | +3.08 |
| isotropic | 15 | 2.0 | | +0.92 | +9.53 | +9.60 | +14.54 |

Noise along the normals leaves the geometric fit unbiased: the bias is the direction of the noise. The rows with
normal or isotropic noise (the full table has r = 8 cm too) also show the correction's limit: it assumes the
residual scatter is range noise along the rays and overcorrects when it is not (see "Limits" below). At
sigma / r = 0.25 (r 8 cm, sigma 2 cm) the second-order correction leaves +2 to +4 mm.

**The fix** (`dbh.noise_correction`, default on; C_NLS and C_NLSN): after the geometric fit, `dbh.fit.debias_cylinders`
solves the corrected score sum_i (d_i grad d_i - b_i) = 0 by four Gauss-Newton steps, b_i = E[d_i grad d_i] under
each point's noise covariance, by three-point Gauss-Hermite quadrature along the covariance's square-root factors
(exact to second order, and it carries all five cylinder parameters, tilt included). The covariance:

* with per-point viewpoints (`estimate_trees(..., viewpoints=(N, 3))`, `select_slices(..., viewpoints=)`): the ray of
  each point (`dbh.fit.ray_noise_factors`);
* without them (`treeslam dbh --map FILE`): placed from the arc the sub-slice's inliers cover (`dbh.fit.arc_noise_factors`).
  Far viewers at azimuth w see the half circle |u - w| < 90 deg, so an arc from u0 to u1 was seen from [u0 + 90, u1 - 90]
  (its mid-angle when it covers less than 180 deg); each point's covariance is the mean of v vT over the viewers that see
  it, weighted by cos(u - w) (the density of returns). Only sub-slices that look like one arc are corrected: the largest
  angular gap at least `noise_min_gap_deg` (60) and at least twice the next (two opposite views leave two similar gaps
  at the flanks, which this model would misplace); stems seen all around are left alone, as their bias is small.

sigma is `dbh.range_noise_m`, or by default estimated per sub-slice from its residuals: sum d_i^2 = sum sigma^2
|F_i^T n_i|^2 x the variance ratio of a Gaussian truncated at RANSAC's eps (`dbh.fit.estimate_range_noise`; eps = 2 cm
is about sigma on the HDL-32, so the untruncated estimate is 30 % low). A sub-slice keeps its geometric fit when its
sigma exceeds 0.4 r (beyond the second-order expansion; `MAX_NOISE_RADIUS_RATIO`) or the radius would move by more than
2 sigma. The estimated sigma serves the SLAM maps better than the sensor's 2 cm (their shells are thicker). Cost
(`fit_slices`, median of 5, correction off -> on, same run, load 5-6 on the shared 2-core machine): 218 trees of the
seed-1 30 s drives 5.07 -> 6.50 s (x 1.28); 240 trees of the seed-1 loops 6.93 -> 7.11 s and 4.52 -> 5.63 s in two
runs (x 1.03-1.25: only one-arc sub-slices are refitted).

**One-sided bench** (`nice -n 10 .venv/bin/python bench/dbh_onesided.py`: 300 ray-cast stems, DBH 12-40 cm, seed 1;
bias / RMSE, cm; "before" is the same code with `noise_correction: false`, the method before this change; with the
earlier 60-tree run the before figures were -0.18, -0.53, -1.07 one-sided and -0.13 two-sided):

| views | range noise | before (geometric fit) | after: default (no viewpoints) | after: with viewpoints |
|---|---|---|---|---|
| one side | 0.5 cm | -0.10 / 0.39 | +0.02 / 0.39 | +0.02 / 0.39 |
| one side | 1 cm | -0.40 / 0.84 | +0.16 / 0.85 | +0.14 / 0.85 |
| one side | 2 cm (HDL-32) | -1.30 / 2.11 | -0.07 / 2.09 | -0.21 / 1.96 |
| two sides | 0.5 cm | -0.02 / 0.08 | -0.02 / 0.08 | -0.02 / 0.08 |
| two sides | 1 cm | -0.04 / 0.16 | -0.04 / 0.16 | -0.04 / 0.16 |
| two sides | 2 cm | -0.15 / 0.42 | -0.17 / 0.42 | -0.16 / 0.44 |
| four sides | 0.5 cm | -0.01 / 0.05 | -0.01 / 0.05 | -0.01 / 0.05 |
| four sides | 1 cm | -0.02 / 0.10 | -0.02 / 0.10 | -0.04 / 0.11 |
| four sides | 2 cm | -0.11 / 0.30 | -0.11 / 0.30 | -0.17 / 0.34 |

One side, 2 cm: n_cyls 1 +0.18 / 2.08 (before -1.35 / 1.93); eps 4 cm +0.06 / 1.75 (before -1.58 / 2.06); with the
sensor's sigma fixed at 2 cm instead of estimated it overcorrects (+0.59 / 2.22; with viewpoints +0.41 / 2.21): the
synthetic stems have only two lidar rings per 12 cm sub-slice, and the corrected score's small-sample bias is positive.

**Simulated maps** (truth poses; seeds 1 and 2, the slices of `bench/dbh_table.py` and `bench/dbh_sigma.py`; default
method; bias / RMSE, cm):

| maps | trees | before | after |
|---|---|---|---|
| loops (stems seen from several sides) | 480 | -0.34 / 0.46 | -0.30 / 0.43 |
| 30 s drives (mostly one side) | 427 -> 424 | -0.72 / 0.95 | -0.24 / 0.80 |

Per site on the 30 s drives (seed 1 / seed 2), before -> after: young -0.69 / -0.76 -> -0.22 / -0.31, mixed -0.60 /
-0.76 -> -0.02 / -0.18, mature -0.56 / -0.40 -> -0.14 / +0.01, maple -0.88 / -0.82 -> -0.51 / -0.27 (maple keeps
its bark-relief bias). Three young seed-2 trees of 10-16 cm are fit_failed after (sub-slice spread 26-32 %);
the other failures of thin stems are what `MAX_NOISE_RADIUS_RATIO` prevents (at 0.5 six trees changed status,
without it nine).

The paper's table on the seed-1 truth-pose loops (240 trees), before -> after, at each method's best setting:

| method | before RMSE / bias / fail | after |
|---|---|---|
| A_N + C_NLS, V_median, h 60, n_cyls 5, eps 2 (default) | 0.45 / -0.33 / 0 % | 0.41 / -0.30 / 0 % |
| A_N + C_NLS, V_median, h 60, n_cyls 4, eps 3 (best) | 0.42 / -0.29 / 0 % | 0.38 / -0.24 / 0 % |
| A_N + C_NLS, V_mean, h 60, n_cyls 4, eps 3 (best V_mean) | 0.40 / -0.27 / 0 % | 0.36 / -0.22 / 0 % |
| A_LLS + C_NLS, V_median, q 25, h 50, n_cyls 3, eps 3 | 0.47 / -0.32 / 0 % | 0.43 / -0.28 / 0 % |
| A_N + C_NLSN, V_median, q 25, h 50, n_cyls 1, eps 3 | 0.59 / -0.20 / 0 % | 0.58 / -0.16 / 0 % |
| A_LLS + C_NLSN, V_median, q 25, h 50, n_cyls 3, eps 3 | 0.50 / -0.35 / 0.42 % | 0.46 / -0.30 / 0.42 % |

(The tables at the top of this page are now a grid run with the correction and every later change: default 0.41 /
-0.29 cm there, as in the "after" column. The circle-only methods A_N and A_LLS are not corrected.)

**dbh_sigma_m.** With the one-sided bias gone, `out_of_roundness` was re-fitted (Gaussian maximum likelihood over the
eight seed-1 truth-pose maps, every map weighted alike, on the captured sub-slice results; `model_error_ratio` stays
0.3): 0.0375 -> 0.0175 (part of the old value stood for the bias of partial arcs). `bench/dbh_sigma.py` after (pooled):
calibration loops 70.8 % within 1 sigma / 96.7 % within 2, 30 s drives 67.9 / 94.0 %, SLAM 71.9 / 100 %; held out loops
70.4 / 95.0 %, 30 s drives 63.6 / 94.2 %, SLAM 97.3 / 100 % (before: 73.8 / 96.7, 56.9 / 93.3, 86.5 / 100 held out).
`tests/test_dbh_sigma.py` (young, seed 3, 20 s) now sees 87 % / 98 % (bias -0.68 -> -0.14 cm); its band is 55-90 %.

**Limits.** (1) The correction assumes that range noise along the rays dominates the residual scatter; noise along the
normals (a smeared SLAM surface, bark relief comparable to the range noise) is then overcorrected (the table above).
On the simulated SLAM maps it still helps (graph mode, trees detected on `map.ply`, bias / RMSE cm before -> after:
30 s at 1 m/s mature seed 1 -1.54 / 1.79 -> -1.24 / 1.62, mixed seed 2 -1.00 / 1.19 -> -0.67 / 1.10, fail rates
unchanged; the demo's mature loop -0.43 / 1.03 -> -0.42 / 1.04). (2) Without viewpoints, stems seen from opposite sides are not corrected; their bias is -0.15 cm at 2 cm noise.
(3) The per-keyframe trunk detections of the graph (`dbh/segment.py`) do not use it yet. (4) The demo's loop map keeps
its -0.43 cm: its stems are seen from several sides (only a few of its sub-slices pass the one-arc test), so that bias
is not this mechanism (truth-pose loops: -0.30 cm after, mostly maple's bark and the tape riding on the ridges).
"""


def truth_boxes(trees: np.ndarray) -> list[TreeBox]:
    """The paper's manual boxes from the truth: the stem at breast height +/- its radius + BOX_MARGIN_M, 1 m below to 4 m above its ground."""
    return [TreeBox(int(t["tree_id"]), t["x_bh"] - t["dbh_m"] / 2 - BOX_MARGIN_M, t["y_bh"] - t["dbh_m"] / 2 - BOX_MARGIN_M,
                    t["z_ground"] - 1.0, t["x_bh"] + t["dbh_m"] / 2 + BOX_MARGIN_M, t["y_bh"] + t["dbh_m"] / 2 + BOX_MARGIN_M,
                    t["z_ground"] + 4.0) for t in trees]


def site_slices(site: str, config: DbhConfig, seed: int = 1) -> tuple[TreeSlices, dict]:
    """The cached 0.60 m slices of a site's scored trees, and their truth (the simulation of ``seed``)."""
    path = CACHE / (f"dbh_slices_{site}.npz" if seed == 1 else f"dbh_slices_{site}_seed{seed}.npz")
    if path.is_file():
        d = np.load(path, allow_pickle=False)
        slices = TreeSlices(d["tree_ids"], d["center_xy"], d["z_ground"], d["breast_z"], d["points"], d["tree_index"],
                            float(d["thickness"]), [""] * len(d["tree_ids"]), [""] * len(d["tree_ids"]))
        truth = {k[6:]: d[k] for k in d.files if k.startswith("truth_")}
        return slices, truth
    m = load_site(site, seed=seed)
    trees = m.trees
    distance = min_observation_distance(np.column_stack([trees["x_bh"], trees["y_bh"]]), m.trajectory)
    scored = (distance <= MAX_DISTANCE_M) & (trees["dbh_m"] >= MIN_DBH_M)
    trees, distance = trees[scored], distance[scored]
    rng = np.random.default_rng(0)
    if len(trees) > MAX_TREES_PER_SITE:
        pick = np.sort(rng.choice(len(trees), MAX_TREES_PER_SITE, replace=False))
        trees, distance = trees[pick], distance[pick]
    ground = build_dtm(m.points, config.ground)
    slices = select_slices(m.points, truth_boxes(trees), ground, config, thickness_m=max(H_VALUES))
    # thin every slice to a mobile-lidar density (the grid refits it ~1000 times)
    order = rng.permutation(len(slices.points))
    rank = np.empty(len(order), np.int64)
    sorted_idx = order[np.argsort(slices.tree_index[order], kind="stable")]
    counts = np.bincount(slices.tree_index, minlength=len(slices))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank[sorted_idx] = np.arange(len(order)) - np.repeat(starts, counts)
    keep = rank < MAX_SLICE_POINTS
    slices = TreeSlices(slices.tree_ids, slices.center_xy, slices.z_ground, slices.breast_z, slices.points[keep],
                        slices.tree_index[keep], slices.thickness_m, slices.status, slices.reason)
    truth = {"dbh_m": trees["dbh_m"], "x_bh": trees["x_bh"], "y_bh": trees["y_bh"], "z_ground": trees["z_ground"],
             "distance_m": distance, "lean_deg": trees["lean_deg"]}
    np.savez(path, tree_ids=slices.tree_ids, center_xy=slices.center_xy, z_ground=slices.z_ground,
             breast_z=slices.breast_z, points=slices.points.astype(np.float32), tree_index=slices.tree_index,
             thickness=slices.thickness_m, **{f"truth_{k}": v for k, v in truth.items()})
    return slices, truth


def merge(parts: list[TreeSlices]) -> tuple[TreeSlices, np.ndarray]:
    """One TreeSlices of every site (so each grid point is a single batched call), and each tree's site index."""
    offset = np.cumsum([0] + [len(p) for p in parts[:-1]])
    merged = TreeSlices(
        np.concatenate([p.tree_ids for p in parts]),
        np.concatenate([p.center_xy for p in parts]),
        np.concatenate([p.z_ground for p in parts]),
        np.concatenate([p.breast_z for p in parts]),
        np.concatenate([p.points.astype(float) for p in parts]),
        np.concatenate([p.tree_index + o for p, o in zip(parts, offset)]),
        min(p.thickness_m for p in parts),
        [""] * sum(len(p) for p in parts),
        [""] * sum(len(p) for p in parts),
    )
    site_of = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return merged, site_of


def score(dbh: np.ndarray, truth: np.ndarray, ok: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float, float]:
    """RMSE (cm), bias (cm) and fail rate (%) the paper's way over the trees in ``mask``."""
    mask = np.ones(len(dbh), bool) if mask is None else mask
    error = dbh[mask] - truth[mask]
    failed = ~ok[mask] | ~np.isfinite(error) | (np.abs(np.nan_to_num(error, nan=1.0)) > 0.20)
    good = error[~failed]
    rmse = 100 * float(np.sqrt(np.mean(good**2))) if len(good) else float("nan")
    bias = 100 * float(np.mean(good)) if len(good) else float("nan")
    return rmse, bias, 100 * float(failed.mean()) if len(error) else float("nan")


def votes(results) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """V_median and V_mean of the same sub-slice cylinders, and which trees are ok."""
    ok = np.array([r.status == "ok" for r in results])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        d = [np.array(r.cylinder_diameters_m, float) for r in results]
        med = np.array([np.nanmedian(x) if ok_ else np.nan for x, ok_ in zip(d, ok)])
        mean = np.array([np.nanmean(x) if ok_ else np.nan for x, ok_ in zip(d, ok)])
    return med, mean, ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sites", nargs="+", default=list(SITES), choices=SITES)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "dbh-methods.md")
    parser.add_argument("--quick", action="store_true", help="A reduced grid (q 20, n_cyls 1/3/5, h 20/40/60, eps 1/2): a smoke run.")
    args = parser.parse_args()
    base = DbhConfig()
    started = time.perf_counter()
    parts, truths = [], []
    for site in args.sites:
        t0 = time.perf_counter()
        s, t = site_slices(site, base)
        parts.append(s)
        truths.append(t)
        print(f"{site}: {len(s)} trees scored, {len(s.points)} slice points ({time.perf_counter() - t0:.1f} s)", flush=True)
    prep_seconds = time.perf_counter() - started
    slices, site_of = merge(parts)
    truth = np.concatenate([t["dbh_m"] for t in truths])
    q_values, n_cyls, h_values, eps_values = (Q_VALUES, N_CYLS, H_VALUES, EPS_VALUES)
    if args.quick:
        q_values, n_cyls, h_values, eps_values = (20,), (1, 3, 5), (0.2, 0.4, 0.6), (0.01, 0.02)

    grid_started = time.perf_counter()
    normals = {}
    for q in q_values:
        normals[q] = slices.normals(q)
    normals_seconds = time.perf_counter() - grid_started
    rows = []  # (method, voting, q, n, h, eps, rmse, bias, fail, per-site list)
    calls = 0
    total = sum(len(q_values) if (a == "A_LLS" or c == "C_NLSN") else 1 for a, c in METHODS.values()) * len(n_cyls) * len(h_values) * len(eps_values)
    default_results = None
    for name, (axis, cylinder) in METHODS.items():
        uses_q = axis == "A_LLS" or cylinder == "C_NLSN"
        for q, n, h, eps in itertools.product(q_values if uses_q else (None,), n_cyls, h_values, eps_values):
            cfg = base.model_copy(update={"axis": axis, "cylinder": cylinder, "q": q or 20, "n_cyls": n,
                                          "slice_thickness_m": h, "ransac_eps_m": eps})
            results = fit_slices(slices, cfg, normals=normals[q] if uses_q else None)
            calls += 1
            med, mean, ok = votes(results)
            for voting, dbh in (("V_median", med), ("V_mean", mean)):
                per_site = [score(dbh, truth, ok, site_of == i) for i in range(len(args.sites))]
                rows.append((name, voting, q, n, h, eps, *score(dbh, truth, ok), per_site))
            if (axis, cylinder, n, h, eps) == ("A_N", "C_NLS", 5, 0.6, 0.02):
                default_results = results
            if calls % 25 == 0:
                print(f"  {calls}/{total} fits, {time.perf_counter() - grid_started:.0f} s", flush=True)
    grid_seconds = time.perf_counter() - grid_started

    def best(name, voting):
        cands = [r for r in rows if r[0] == name and r[1] == voting and np.isfinite(r[6])]
        return min(cands, key=lambda r: r[6]) if cands else None

    lines = []
    lines.append("# DBH methods on simulated maps: the paper's table reproduced\n")
    lines.append("Generated by `nice -n 10 .venv/bin/python bench/dbh_table.py` "
                 f"({'quick grid' if args.quick else 'full grid'}; sites: {', '.join(args.sites)}). "
                 "Maps: every 5th scan of each site's loop at 0.5 m/s placed with its exact ground-truth pose "
                 "(only DBH is measured). Boxes from the truth (stem +/- radius + 0.25 m, branches included); "
                 f"slices thinned to <= {MAX_SLICE_POINTS} points per tree, at most {MAX_TREES_PER_SITE} trees per site (seeded); "
                 f"trees with DBH >= {100 * MIN_DBH_M:.0f} cm observed closer than {MAX_DISTANCE_M:.0f} m: "
                 f"{len(slices)} trees ({', '.join(f'{s} {len(p)}' for s, p in zip(args.sites, parts))}). "
                 "Failure = not ok (too few points, fit failed) or |error| > 20 cm; failures are left out of RMSE and bias.\n")
    for voting in ("V_median", "V_mean"):
        lines.append(f"\n## Best hyperparameters per method, {voting}\n")
        header = "| | " + " | ".join(METHODS) + " |"
        lines.append(header)
        lines.append("|---" * (len(METHODS) + 1) + "|")
        bests = [best(name, voting) for name in METHODS]
        fmt = lambda f, r: f(r) if r is not None else "-"  # noqa: E731
        lines.append("| RMSE (cm) | " + " | ".join(fmt(lambda r: f"{r[6]:.2f}", r) for r in bests) + " |")
        lines.append("| Bias (cm) | " + " | ".join(fmt(lambda r: f"{r[7]:+.2f}", r) for r in bests) + " |")
        lines.append("| Fail rate (%) | " + " | ".join(fmt(lambda r: f"{r[8]:.2f}", r) for r in bests) + " |")
        lines.append("| q | " + " | ".join(fmt(lambda r: "N/A" if r[2] is None else str(r[2]), r) for r in bests) + " |")
        lines.append("| n_cyls | " + " | ".join(fmt(lambda r: str(r[3]), r) for r in bests) + " |")
        lines.append("| h (cm) | " + " | ".join(fmt(lambda r: f"{100 * r[4]:.0f}", r) for r in bests) + " |")
        lines.append("| eps (cm) | " + " | ".join(fmt(lambda r: f"{100 * r[5]:.0f}", r) for r in bests) + " |")
    lines.append("\n## The paper's table (real mobile lidar, ICP maps, V_median), for comparison\n")
    lines.append("| | " + " | ".join(METHODS) + " |")
    lines.append("|---" * (len(METHODS) + 1) + "|")
    for label, k, f in (("RMSE (cm)", 0, "{:.2f}"), ("Bias (cm)", 1, "{:+.2f}"), ("Fail rate (%)", 2, "{:.2f}"),
                        ("q", 3, "{}"), ("n_cyls", 4, "{}"), ("h (cm)", 5, "{}"), ("eps (cm)", 6, "{}")):
        lines.append(f"| {label} | " + " | ".join("N/A" if PAPER[m][k] is None else f.format(PAPER[m][k]) for m in METHODS) + " |")
    lines.append("\n## Per site (V_median, each method at its best overall setting): RMSE cm / bias cm / fail %\n")
    lines.append("| method | " + " | ".join(args.sites) + " |")
    lines.append("|---" * (len(args.sites) + 1) + "|")
    for name in METHODS:
        r = best(name, "V_median")
        if r is None:
            continue
        lines.append(f"| {name} | " + " | ".join(f"{a:.2f} / {b:+.2f} / {c:.1f}" for a, b, c in r[9]) + " |")
    # the default method (the paper's best setting) and the honesty of its sigma
    if default_results is not None:
        dbh = np.array([r.dbh_m for r in default_results])
        sig = np.array([r.dbh_sigma_m for r in default_results])
        ok = np.array([r.status == "ok" for r in default_results])
        err = dbh - truth
        good = ok & np.isfinite(err) & (np.abs(np.nan_to_num(err, nan=1)) <= 0.2)
        coverage = float(np.mean(np.abs(err[good]) <= sig[good]))
        coverage2 = float(np.mean(np.abs(err[good]) <= 2 * sig[good]))
        rmse, bias, fail = score(dbh, truth, ok)
        lines.append("\n## Default method (A_N + Hyper + C_NLS + V_median, h 60 cm, n_cyls 5, eps 2 cm)\n")
        lines.append(f"RMSE {rmse:.2f} cm, bias {bias:+.2f} cm, fail rate {fail:.2f} % over {len(dbh)} trees; "
                     f"|error| <= 1 sigma for {100 * coverage:.1f} % of the non-failed trees (2 sigma: {100 * coverage2:.1f} %); "
                     f"median sigma {100 * np.nanmedian(sig[good]):.2f} cm.\n")
    lines.append("\n## Time\n")
    lines.append(f"Slices cut (or read from the cache) in {prep_seconds:.1f} s; the grid ({calls} batched fits x 2 votes "
                 f"= {len(rows)} method/hyperparameter combinations over {len(slices)} trees) took {grid_seconds:.1f} s, "
                 f"of which normals {normals_seconds:.1f} s, on a shared 2-core machine (`nice -n 10`).\n")
    text = "\n".join(lines) + "\n" + NOTES
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
