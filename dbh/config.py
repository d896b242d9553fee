"""Config section ``dbh``: diameter estimation and trunk segmentation.

The defaults are the paper's best method (Tremblay et al., Table "Results of
our diameter estimation methods"): A_N + Hyper + C_NLS + V_median with
h = 0.60 m, n_cyls = 5, eps = 0.02 m (q = 20 is unused by A_N but kept).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from treeslam.config_base import StrictModel

AxisMethod = Literal["A_N", "A_LLS"]
CylinderMethod = Literal["none", "C_NLS", "C_NLSN"]
VotingMethod = Literal["V_median", "V_mean"]
CircleMethod = Literal["hyper", "pratt", "taubin"]


class GroundConfig(StrictModel):
    """Raster digital terrain model (DTM)."""

    cell_m: float = Field(1.0, gt=0.05, le=10.0)
    """Raster cell size, metres."""
    percentile: float = Field(2.0, ge=0.0, le=50.0)
    """Ground height of a cell = this percentile of its points' z, percent (low, to ignore understory)."""
    max_step_m: float = Field(0.3, gt=0.0)
    """A cell more than this above or below the median of its 5x5 neighbourhood is an outlier (shrub, trunk or noise), metres."""


class SegmentConfig(StrictModel):
    """Automatic trunk detection in a height-normalised band."""

    band_min_m: float = Field(1.0, ge=0.0)
    """Lower edge of the detection band, metres above ground."""
    band_max_m: float = Field(2.0, gt=0.0)
    """Upper edge of the detection band, metres above ground."""
    cluster_cell_m: float = Field(0.05, gt=0.005, le=0.5)
    """Cell size of the 2D occupancy grid whose 8-connected components are trunk candidates, metres."""
    min_radius_m: float = Field(0.02, gt=0.0)
    """Smallest plausible trunk radius, metres."""
    max_radius_m: float = Field(0.5, gt=0.0)
    """Largest plausible trunk radius, metres."""
    min_points: int = Field(30, ge=6)
    """Fewest band points a trunk candidate must hold."""
    n_sub_bands: int = Field(4, ge=1, le=20)
    """The band is cut into this many sub-bands; a trunk must have points in most of them (vertical continuity)."""
    min_arc_deg: float = Field(60.0, ge=0.0, le=360.0)
    """Smallest angular coverage of the fitted circle by the candidate's points, degrees."""
    max_residual_ratio: float = Field(0.25, gt=0.0)
    """Largest RMS circle residual as a fraction of the radius (branches and shrubs score worse)."""
    max_points: int = Field(150, ge=30)
    """Candidates with more band points are thinned to this many before fitting (bounds time and memory)."""

    @model_validator(mode="after")
    def _check_ranges(self) -> "SegmentConfig":
        if self.band_max_m <= self.band_min_m:
            raise ValueError("band_max_m must be above band_min_m")
        if self.max_radius_m <= self.min_radius_m:
            raise ValueError("max_radius_m must be above min_radius_m")
        return self


class DbhConfig(StrictModel):
    """DBH estimation parameters; defaults are the paper's best method."""

    breast_height_m: float = Field(1.3, gt=0.0, le=3.0)
    """Breast height above the ground, metres."""
    slice_thickness_m: float = Field(0.60, gt=0.0, le=2.0)
    """Slice thickness h around breast height, metres."""
    n_cyls: int = Field(5, ge=1, le=20)
    """Number of vertical sub-slices (one cylinder each) that vote, n_cyls."""
    q: int = Field(20, ge=3, le=200)
    """Neighbours of the PCA surface normals (used by A_LLS and C_NLSN only)."""
    ransac_eps_m: float = Field(0.02, gt=0.0, le=0.5)
    """RANSAC inlier tolerance eps on the point-to-circle distance, metres."""
    ransac_iterations: int = Field(100, ge=1, le=10000)
    """RANSAC hypotheses (three-point circles) per sub-slice."""
    axis: AxisMethod = "A_N"
    """Axis method: A_N (vertical) or A_LLS (third right singular vector of the normals)."""
    cylinder: CylinderMethod = "C_NLS"
    """Cylinder refinement: none, C_NLS (geometric least squares) or C_NLSN (plus the normals penalty)."""
    voting: VotingMethod = "V_median"
    """How the sub-slice diameters become the DBH: V_median or V_mean."""
    circle: CircleMethod = "hyper"
    """Algebraic circle fit: hyper (Al-Sharadqah & Chernov 2009), pratt or taubin."""
    normals_weight: float = Field(1.0, ge=0.0)
    """Weight of the normals penalty of C_NLSN, metres per unit of (n . a)."""
    nls_iterations: int = Field(15, ge=1, le=100)
    """Levenberg-Marquardt iterations of the cylinder fit."""
    min_points_per_cylinder: int = Field(8, ge=5)
    """A sub-slice with fewer points (or RANSAC inliers) gives no cylinder."""
    max_points_per_cylinder: int = Field(400, ge=20)
    """Sub-slices with more points are thinned (seeded) to this many: bounds the batched fits' memory."""
    max_dbh_m: float = Field(2.0, gt=0.0)
    """Largest plausible diameter, metres: larger fits are rejected as failed."""
    min_cylinder_share: float = Field(0.5, ge=0.0, le=1.0)
    """Share of the n_cyls sub-slices that must give a plausible cylinder for a DBH (else fit_failed)."""
    model_error_ratio: float = Field(0.3, ge=0.0)
    """Systematic part of dbh_sigma_m as a fraction of the cylinders' RMS residual: a fitted circle runs through
    the middle of the bark's roughness, a tape around its ridges; calibrated on the simulated maps of seed 1
    (bench/dbh_sigma.py, docs/dbh-methods.md)."""
    out_of_roundness: float = Field(0.0175, ge=0.0, le=0.5)
    """RMS relative amplitude of a stem's ovality and of its three lobes (each), for the shape part of
    dbh_sigma_m: a stem seen over part of its circumference is measured rounder or flatter than its mean.
    Calibrated with model_error_ratio (Gaussian maximum likelihood) on seed 1 of bench/dbh_sigma.py."""
    surface_noise_m: float = Field(0.015, gt=0.0, le=0.5)
    """Shell thickness (1.4826 x median |radial residual|) of a well-registered stem in this sensor's maps, metres;
    a thicker shell counts as map error in dbh_sigma_m. 0.015 m: the simulated HDL-32 (2 cm range noise) on
    truth-pose maps; lower it for a less noisy scanner (TLS)."""
    noise_correction: bool = True
    """C_NLS / C_NLSN: remove the bias a lidar's range noise (along the rays, not the normals) gives a geometric fit:
    stems seen from one side come out about 2 sigma^2 / r thin in radius (docs/dbh-methods.md). The rays come
    from per-point viewpoints where given, else from the arc each sub-slice covers."""
    range_noise_m: float | None = Field(None, gt=0.0, le=0.5)
    """Range noise (one sigma) of the correction, metres; None estimates it per sub-slice from the residuals."""
    noise_min_gap_deg: float = Field(60.0, ge=0.0, le=360.0)
    """Without viewpoints, only sub-slices whose points leave an angular gap at least this wide are corrected
    (seen from one side or a limited range of sides, which the arc model places), degrees."""
    max_tilt_deg: float = Field(35.0, gt=0.0, le=90.0)
    """A cylinder whose axis leans more than this from the vertical is rejected (a branch, not a stem), degrees."""
    max_cylinder_spread: float = Field(0.25, gt=0.0)
    """Largest robust relative spread (1.4826 MAD / median; for two, their standard deviation / mean) of the sub-slice diameters;
    beyond it the tree is fit_failed (the sub-slices fitted different things: branches, clutter)."""
    continuity_filter: bool = True
    """RANSAC draws and scores circles only on vertically continuous points (columns occupied through
    most of the slice), so branches and foliage cannot outvote the stem; off = the paper's plain RANSAC."""
    tape_correction: bool = True
    """Add to each ok DBH the excess of a tape over the fitted circle, metres: a tape rides on the bark's ridges, the
    fit runs through the middle of the relief (dbh.bark: the relief's variance from the angular profile of the radial
    residuals of two independent halves of the points, pooled over the stems of a call by empirical Bayes, then a
    Monte Carlo table of the convex hull's perimeter, and no stem above the stand's upper quartile). Stems with a
    smeared shell or too thin for the sensor's noise get none. For rough bark (maple) it removes most of the fit's bias
    against the tape (simulated maple loop, graph mode: -0.45 -> -0.05 cm, RMSE 0.73 -> 0.70); smooth-bark stands get
    nothing (young, mixed and mature loops, graph mode: the same DBH to the millimetre; docs/dbh-methods.md "Tape
    correction"). False: the paper's fit as it is."""
    bark_visibility: float = Field(0.125, gt=0.0, le=1.0)
    """Share of the tape-relevant bark relief variance that the binned residual profile shows beyond the modelled
    losses (bin width, harmonics removal, the angular blur of range noise, the window), dimensionless. An empirical
    factor of the sensor and the bark: it also stands for shadowing at grazing incidence and for relief that changes
    within a few cm of height (seen by a tape at one height, averaged away over the slice). 0.125: the simulated
    HDL-32 (2 cm range noise), calibrated on the truth-pose loop maps of seed 1 so that rough- and smooth-bark sites
    share one bias (bench/dbh_tape.py --calibrate); not calibrated for other scanners (1 = the model's losses only)."""
    seed: int = 0
    """Seed of RANSAC sampling and thinning (runs are reproducible)."""
    ground: GroundConfig = GroundConfig()
    segment: SegmentConfig = SegmentConfig()
