"""Tape DBH from a fitted stem: the bark relief a tape rides over.

A least-squares circle runs through the middle of the bark's relief, a diameter tape rides on its
ridges: the tape's perimeter is that of the relief's convex hull, longer than the circle's. This
module measures the relief of each fitted stem from its residuals and predicts the tape's excess.

* ``bark_relief``: per stem, the radial residuals about the fitted axis, less their smooth part
  (a taper and tilt, and harmonics up to ``RELIEF_HARMONICS`` of the angle: ovality, lobes, and the
  slowly varying bias that range noise along the rays gives at changing incidence), averaged in
  angular bins over the slice's height (ridges and furrows are vertically continuous, the range
  noise is not). The points are split at random into two halves, each fitted and binned on its own:
  the product of the two halves' bin means has the relief's binned variance as expectation whatever
  the noise (independent halves), so no noise model is needed. Averaged over random splits and bin
  phases; the estimate's own variance comes from the halves' within-bin scatter.
* ``shrink_relief``: empirical Bayes over the stems of one call (the per-stem estimate is noisy
  under a mobile lidar's 2 cm noise; the stand's mean is not).
* ``stand_capped``: no stem's excess above the stand's upper quartile (bark is a stand's, a one-off structure is not).
* ``tape_excess``: the tape's DBH minus the fitted circle's for that relief, from a Monte Carlo
  table (``simulate_tape_excess``) of random reliefs on circles, after dividing the measured variance
  by what the bins can show of it (``relief_transfer``, ``truncation_gain``, and the empirical
  ``bark_visibility`` of the config).

Relief model (a documented assumption, not measured per stem): at breast height the relief is a
random function of the angle, linear between independent Gaussian values spaced ``RIDGE_SPACING_M``
of circumference apart (bark plates and furrows a few cm wide). Units: metres, radians.
"""

from __future__ import annotations

import numpy as np

from dbh.fit import orthonormal_frames

RELIEF_BINS = 32
"""Angular bins of the relief profile over the full circumference."""
RELIEF_HARMONICS = 6
"""Harmonics of the angle up to this order are shape or view-dependent noise bias, not bark: removed before binning
(3 left a one-sided smooth 10 cm stem with as much "relief" as a maple; 6 removes 90 % of it)."""
RELIEF_MIN_BIN_POINTS = 4
"""A bin enters the estimate only if both halves hold at least this many points in it."""
RELIEF_SPLITS = 4
"""Random half-splits averaged per stem."""
RELIEF_PHASES = 2
"""Bin phases (offsets of a fraction of a bin) averaged per split."""
RELIEF_MIN_SHARE = 0.5
"""A stem whose usable bins cover less than this share of the circumference gets no relief (NaN)."""
RELIEF_WINDOW_SHELLS = 2.0
"""Only points within this many shell thicknesses of the fitted surface enter the relief (branches, clutter out)."""
SPLIT_AVERAGE_VARIANCE = 0.2
"""Variance of the estimate averaged over the splits and phases per one split's and phase's: measured on smooth
synthetic stems (tests/test_dbh_bark.py; halves of different splits share points, the phases share bins)."""
MIN_RELIEF_TRANSFER = 0.03
"""Stems whose bins would show less than this share of the relief's variance (``relief_transfer``) get no correction."""
MAX_SHELL_RATIO = 1.5
"""A stem whose shell is thicker than this many times the sensor's (``surface_noise_m``) is smeared or doubled
by map error, whose structure is not bark: it gets no tape correction."""
STAND_EXCESS_QUANTILE = 0.75
"""No stem's tape excess exceeds this quantile of its stand's (the stems of one call, an uncorrected stem counting 0):
bark is shared by many stems of a stand, a one-off structure is not (a stem the map's poses blurred, a branch, the
relief estimate's own noise). On the simulated loops: maple graph-mode map DBH bias -0.45 -> -0.05 cm (RMSE 0.73 -> 0.70),
where uncapped it gave +0.04 (0.79); young's four blurred stems that took 0.8-1.2 cm each keep none (docs/dbh-methods.md).
A stand whose rough-barked stems are fewer than a quarter gets no correction."""
RIDGE_SPACING_M = 0.03
"""Assumed spacing of independent relief values along the circumference (bark plate width), metres."""


def bark_relief(points: np.ndarray, tree_index: np.ndarray, centers: np.ndarray, axes: np.ndarray, radii: np.ndarray,
                window: np.ndarray, rng: np.random.Generator, weights: np.ndarray | None = None,
                bins: int = RELIEF_BINS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Variance (T,) of the vertically continuous bark relief of T fitted stems, m^2, the variance (T,) of that
    estimate, m^4 (from the halves' within-bin scatter), and the share (T,) of the circumference's bins used.

    ``points (K, 3)`` of stems ``tree_index (K,)``; per stem ``centers (T, 3)`` a point on the axis,
    ``axes (T, 3)`` unit, ``radii (T,)`` the fitted radius, ``window (T,)`` the half-width of the shell kept
    around the stem's smooth shape (m). NaN for a stem without a finite fit or with too few bins. Unbiased (may be negative for
    a smooth stem): the mean over bins of the product of two independent halves' bin means.
    """
    T = len(radii)
    out = np.full(T, np.nan)
    noise = np.full(T, np.nan)
    share = np.zeros(T)
    fitted = np.isfinite(radii) & np.all(np.isfinite(axes), axis=1) & np.all(np.isfinite(centers), axis=1)
    if T == 0 or not fitted.any():
        return out, noise, share
    keep = fitted[tree_index]
    p, t = np.asarray(points, float)[keep], np.asarray(tree_index)[keep]
    w_pt = np.ones(len(p)) if weights is None else np.asarray(weights, float)[keep]
    ax = np.where(fitted[:, None], axes, [0.0, 0.0, 1.0])
    e1, e2 = orthonormal_frames(ax)
    d = p - np.nan_to_num(centers)[t]
    along = np.einsum("ki,ki->k", d, ax[t])
    radial = d - along[:, None] * ax[t]
    resid = np.linalg.norm(radial, axis=1) - np.nan_to_num(radii)[t]
    # the window is applied around the stem's smooth shape, not around the circle (a tilt or lobe cut by the window
    # would leave structure of its own): the shape is fitted on the points within the window of the circle, then
    # every point within twice that is compared with it
    near = np.abs(resid) <= 2.0 * np.nan_to_num(window)[t]
    t, w_pt, along, radial, resid = t[near], w_pt[near], along[near], radial[near], resid[near]
    theta = np.arctan2(np.einsum("ki,ki->k", radial, e2[t]), np.einsum("ki,ki->k", radial, e1[t]))
    cols = [np.ones_like(theta), along, along * np.cos(theta), along * np.sin(theta)]
    cols += [f(k * theta) for k in range(1, RELIEF_HARMONICS + 1) for f in (np.cos, np.sin)]
    X = np.column_stack(cols)
    inner = np.abs(resid) <= np.nan_to_num(window)[t]
    resid = resid - _harmonic_fit(X, resid, w_pt * inner, t, T)
    near = np.abs(resid) <= np.nan_to_num(window)[t]
    t, w_pt, theta, resid, X = t[near], w_pt[near], theta[near], resid[near], X[near]
    sums = np.zeros(T)
    var_sums = np.zeros(T)
    n_est = np.zeros(T)
    used = np.zeros(T)
    for _ in range(RELIEF_SPLITS):
        half = rng.integers(0, 2, len(t))
        g = 2 * t + half
        res = resid - _harmonic_fit(X, resid, w_pt, g, 2 * T)
        for phase in range(RELIEF_PHASES):
            b = np.floor((theta / (2 * np.pi) % 1.0) * bins + phase / RELIEF_PHASES).astype(np.int64) % bins
            key = g * bins + b
            wsum = np.bincount(key, w_pt, 2 * T * bins).reshape(T, 2, bins)
            rsum = np.bincount(key, w_pt * res, 2 * T * bins).reshape(T, 2, bins)
            r2sum = np.bincount(key, w_pt * res * res, 2 * T * bins).reshape(T, 2, bins)
            count = np.bincount(key, minlength=2 * T * bins).reshape(T, 2, bins)
            filled = count >= RELIEF_MIN_BIN_POINTS
            ok = np.all(filled, axis=1)  # a bin both halves filled
            mean = np.where(filled, rsum / np.maximum(wsum, 1e-300), 0.0)
            # variance of each half's bin mean: the within-bin scatter over the (weighted) count
            scatter = np.where(filled, np.maximum(r2sum / np.maximum(wsum, 1e-300) - mean**2, 0.0), 0.0)
            var_mean = scatter / np.maximum(count - 1, 1)
            k = ok.sum(axis=1)
            good = k >= max(2, int(np.ceil(RELIEF_MIN_SHARE * bins)))
            prod = (mean[:, 0] * mean[:, 1] * ok).sum(axis=1) / np.maximum(k, 1)
            # var(a b) of independent a, b = mean_a^2 var_b + mean_b^2 var_a + var_a var_b, estimated without bias
            var_prod = mean[:, 0] ** 2 * var_mean[:, 1] + mean[:, 1] ** 2 * var_mean[:, 0] - var_mean[:, 0] * var_mean[:, 1]
            var_est = (np.maximum(var_prod, var_mean[:, 0] * var_mean[:, 1]) * ok).sum(axis=1) / np.maximum(k, 1) ** 2
            sums += np.where(good, prod, 0.0)
            var_sums += np.where(good, var_est, 0.0)
            n_est += good
            used += k / bins
    valid = fitted & (n_est > 0)
    out[valid] = sums[valid] / n_est[valid]
    noise[valid] = SPLIT_AVERAGE_VARIANCE * var_sums[valid] / n_est[valid]
    share = used / (RELIEF_SPLITS * RELIEF_PHASES)
    return out, noise, share


def shrink_relief(relief_var: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """Empirical-Bayes posterior means (T,) of the stems' relief variances, m^2, clipped at 0.

    Each measured ``relief_var`` is its stem's true value plus noise of variance ``noise_var`` (m^4). The
    stems of one call share a prior: its mean is the precision-weighted mean of the measurements, itself
    shrunk towards 0 by ``mean^2 / (mean^2 + its standard error^2)`` (a stand whose mean relief is not
    measurably positive gets none); its spread is the robust spread of the measurements less their median noise
    (0 for fewer than 3 stems). Each stem is pulled towards the prior mean by ``noise / (noise + spread)``: a
    smooth stem's noisy positive value adds no tape excess of its own, a stand of rough bark keeps its mean.
    NaN stays NaN.
    """
    v = np.asarray(relief_var, float)
    s2 = np.asarray(noise_var, float)
    good = np.isfinite(v) & np.isfinite(s2)
    out = np.full(v.shape, np.nan)
    if not good.any():
        return out
    w = 1.0 / np.maximum(s2[good], 1e-30)
    mu = float(np.sum(w * v[good]) / np.sum(w))
    mu = max(mu, 0.0) * mu**2 / (mu**2 + 1.0 / np.sum(w))
    spread = 0.0
    if good.sum() >= 3:
        mad = np.median(np.abs(v[good] - np.median(v[good])))
        spread = max(float((1.4826 * mad) ** 2 - np.median(s2[good])), 0.0)
    pull = s2[good] / np.maximum(s2[good] + spread, 1e-30)
    out[good] = np.maximum(v[good] - pull * (v[good] - mu), 0.0)
    return out


def stand_capped(excess: np.ndarray) -> np.ndarray:
    """``excess (T,)`` (m, NaN for a stem without a fit) with no value above the stand's ``STAND_EXCESS_QUANTILE``."""
    excess = np.asarray(excess, float)
    finite = np.isfinite(excess)
    if not finite.any():
        return excess
    return np.where(finite, np.minimum(excess, np.quantile(excess[finite], STAND_EXCESS_QUANTILE)), excess)


def stand_tape_excess(relief_var: np.ndarray, noise_var: np.ndarray, radius: np.ndarray, shell: np.ndarray,
                      visibility: float, stand: np.ndarray) -> np.ndarray:
    """Tape DBH minus fitted DBH (T,), metres, of the stems of one stand: ``shrink_relief`` of the measured relief
    (m^2, its noise m^4), ``tape_excess`` at the fitted ``radius`` (m), ``shell`` (m) and ``visibility``, then
    ``stand_capped`` over the ``stand`` mask (T,) of stems that count (an ok fit; an uncorrected one counts 0).
    0 where there is no correction."""
    excess = np.nan_to_num(tape_excess(shrink_relief(relief_var, noise_var), radius, shell, visibility))
    stand = np.asarray(stand, bool)
    excess[stand] = stand_capped(excess[stand])
    return excess


def _harmonic_fit(X: np.ndarray, y: np.ndarray, w: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Weighted least-squares prediction (K,) of ``y`` on the columns of ``X (K, P)``, separately per group."""
    P = X.shape[1]
    Xt = np.ascontiguousarray(X.T)
    Xwt = Xt * w
    XtX = np.empty((n_groups, P, P))
    for i in range(P):  # P (P + 1) / 2 bincounts over the points: no (K, P, P) temporary
        for j in range(i, P):
            XtX[:, i, j] = XtX[:, j, i] = np.bincount(group, Xwt[i] * Xt[j], n_groups)
    Xty = np.stack([np.bincount(group, Xwt[i] * y, n_groups) for i in range(P)], axis=1)
    scale = np.maximum(np.trace(XtX, axis1=1, axis2=2) / P, 1e-12)
    beta = np.linalg.solve(XtX + 1e-9 * scale[:, None, None] * np.eye(P), Xty[..., None])[..., 0]
    return np.einsum("kp,kp->k", X, beta[group])


def relief_profile(values: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Relief (S, M) at angles ``theta (M,)`` of S profiles linear in angle between ``values (S, K)`` at 2 pi k / K, metres."""
    K = values.shape[1]
    u = (np.asarray(theta) / (2 * np.pi) % 1.0) * K
    i = np.floor(u).astype(np.int64) % K
    f = u - np.floor(u)
    return (1 - f) * values[:, i] + f * values[:, (i + 1) % K]


def hull_perimeter(radius: np.ndarray, theta: np.ndarray, directions: int = 1024) -> np.ndarray:
    """Convex-hull perimeter (S,) of closed curves ``radius (S, M)`` at angles ``theta (M,)``, metres.

    Cauchy's formula: the perimeter of a convex body is the integral of its support function over
    the directions, and the support function of a point set is that of its hull.
    """
    phi = 2 * np.pi * np.arange(directions) / directions
    x, y = radius * np.cos(theta), radius * np.sin(theta)
    out = np.empty(len(radius))
    step = max(1, 4_000_000 // (radius.shape[1] * directions))
    for s in range(0, len(radius), step):  # chunks of curves bound the (S, M, directions) projections' memory
        h = np.max(x[s : s + step, :, None] * np.cos(phi) + y[s : s + step, :, None] * np.sin(phi), axis=1)
        out[s : s + step] = 2 * np.pi * h.mean(axis=1)
    return out


def simulate_tape_excess(relative_sd: float, ridges: float, samples: int = 200, seed: int = 0,
                         points_per_ridge: int = 8) -> float:
    """Mean tape DBH minus fitted DBH, per unit radius, of a unit circle with random relief (Monte Carlo).

    The relief is linear in angle between ``round(ridges)`` independent N(0, relative_sd^2) values
    around the circumference (``relative_sd`` per unit radius); the tape is the perimeter of the
    convex hull / pi, the fit the mean radius x 2 (a least-squares circle through points spread
    evenly in angle).
    """
    K = max(3, int(round(ridges)))
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * (np.arange(K * points_per_ridge) + 0.5) / (K * points_per_ridge)
    e = relief_profile(rng.normal(0.0, relative_sd, (samples, K)), theta)
    return float(np.mean(hull_perimeter(1.0 + e, theta) / np.pi - 2.0 * (1.0 + e.mean(axis=1))))


TABLE_RIDGES = np.array([8, 12, 16, 24, 32, 48, 64, 96, 128], float)
"""Ridges around the circumference (rows of TAPE_EXCESS_TABLE)."""
TABLE_RELATIVE_SD = np.array([0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08])
"""Relief standard deviation per unit radius (columns of TAPE_EXCESS_TABLE)."""
TAPE_EXCESS_TABLE = np.array([
    [-0.00081, -0.00073, -0.0005, 0.00039, 0.00188, 0.00655, 0.01742],
    [-0.00036, -0.00019, 0.00031, 0.00227, 0.00545, 0.01506, 0.03615],
    [-0.00021, 0.00009, 0.00097, 0.00436, 0.00967, 0.02494, 0.05608],
    [-0.00009, 0.00057, 0.00245, 0.00923, 0.019, 0.04423, 0.09014],
    [-0.00006, 0.00108, 0.00414, 0.01419, 0.02748, 0.05936, 0.1144],
    [-0.00002, 0.0023, 0.00775, 0.02289, 0.04092, 0.0815, 0.14868],
    [-0.00002, 0.00361, 0.01091, 0.02941, 0.05052, 0.0969, 0.17234],
    [-0.00001, 0.00584, 0.01553, 0.03836, 0.0636, 0.11803, 0.20512],
    [-0.00001, 0.00746, 0.01865, 0.04428, 0.07218, 0.1316, 0.22586],
])
"""``simulate_tape_excess(sd, ridges, samples=400)`` on the grid (per unit radius); the first column (no relief)
is the Monte Carlo's own discretisation, subtracted in ``tape_excess``. Regenerate: bench/dbh_tape.py --table."""


def relief_transfer(ridges: np.ndarray, blur_rad: np.ndarray, bins: int = RELIEF_BINS,
                    harmonics: int = RELIEF_HARMONICS) -> np.ndarray:
    """Expected ``bark_relief`` per unit relief variance, for the table's relief model (``ridges`` values
    around the circumference, linear in between) seen with a Gaussian angular blur ``blur_rad`` (one sigma).

    Harmonic n of that relief holds ``(2 / K) sinc^4(n / K)`` of its variance; binning keeps
    ``sinc^2(n / bins)`` of it, the blur ``exp(-(n blur)^2)``, the harmonic fit none up to ``harmonics``.
    """
    K = np.asarray(ridges, float)[..., None]
    n = np.arange(harmonics + 1, 8 * 128 + 1, dtype=float)
    blur = np.asarray(blur_rad, float)[..., None]
    return np.sum(2.0 / K * np.sinc(n / K) ** 4 * np.sinc(n / bins) ** 2 * np.exp(-((n * blur) ** 2)), axis=-1)


def truncation_gain(c: float) -> float:
    """How much the mean of normal noise cut at +-c sigma moves per unit shift of its centre (the window keeps
    the points within c shells: a relief of amplitude a shows in the bin means as gain x a)."""
    from scipy.stats import norm

    return float(1.0 - 2.0 * c * norm.pdf(c) / (2.0 * norm.cdf(c) - 1.0))


def tape_excess(relief_var: np.ndarray, radius: np.ndarray, shell: np.ndarray, visibility: float) -> np.ndarray:
    """Tape DBH minus fitted DBH (T,), metres, of stems with a measured ``bark_relief`` (m^2), fitted radius (m)
    and shell thickness (m, the robust radial residual scale).

    The ridges are ``2 pi r / RIDGE_SPACING_M``; the range noise blurs the points' angles by
    ``shell / (sqrt 2 r)`` (the tangential share of noise along rays that hit the stem evenly across
    its projected width); ``visibility`` is the share of the relief's variance that survives beyond
    that model (shadowing at grazing incidence) and the window's ``truncation_gain``. Zero where the relief is not
    positive, and where the bins resolve less than ``MIN_RELIEF_TRANSFER`` of it (thin stems under a noisy
    sensor: dividing by a tiny transfer would turn any residual structure into a tape excess); NaN stays NaN.
    """
    radius = np.asarray(radius, float)
    ridges = np.clip(np.nan_to_num(2 * np.pi * radius / RIDGE_SPACING_M), TABLE_RIDGES[0], TABLE_RIDGES[-1])
    blur = np.asarray(shell, float) / (np.sqrt(2.0) * np.maximum(radius, 1e-6))
    resolved = relief_transfer(ridges, np.nan_to_num(blur))
    transfer = resolved * truncation_gain(RELIEF_WINDOW_SHELLS) ** 2
    var = np.maximum(np.asarray(relief_var, float), 0.0) / (visibility * transfer)
    var = np.where(resolved >= MIN_RELIEF_TRANSFER, var, 0.0)
    rel_sd = np.clip(np.sqrt(var) / np.maximum(radius, 1e-6), 0.0, TABLE_RELATIVE_SD[-1])
    table = TAPE_EXCESS_TABLE - TAPE_EXCESS_TABLE[:, :1]
    # bilinear in (log ridges, relative sd)
    lk = np.log(TABLE_RIDGES)
    x = np.interp(np.log(ridges), lk, np.arange(len(lk)))
    i = np.clip(np.floor(x).astype(np.int64), 0, len(lk) - 2)
    fx = x - i
    col = np.array([np.interp(rel_sd, TABLE_RELATIVE_SD, row) for row in table])  # (rows, T): 9 rows, not per point
    per_radius = (1 - fx) * np.take_along_axis(col, i[None], 0)[0] + fx * np.take_along_axis(col, i[None] + 1, 0)[0]
    return np.where(np.isfinite(relief_var) & np.isfinite(radius), per_radius * radius, np.nan)
