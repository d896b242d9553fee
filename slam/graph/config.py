"""Config section ``slam.graph``: keyframes, noise models, data association, loop closure, ISAM2.

Every noise model of the back end is built from these values in
``slam.graph.noise``; nothing else in the package holds a sigma.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from treeslam.config_base import StrictModel


class KeyframeConfig(StrictModel):
    """When a frame becomes a keyframe (a graph state)."""

    distance_m: float = Field(0.5, gt=0)
    """Travelled distance since the last keyframe that makes a new one, metres. 0.5 m since session 15: against 1 m,
    APE 0.39-0.47 -> 0.34-0.43 cm on the four young seeds and 0.45 -> 0.36 cm on mature (mixed 0.43 -> 0.47), at
    the same real-time rate (``docs/slam-graph.md``, "Keyframes every 0.5 m")."""
    angle_deg: float = Field(15.0, gt=0, le=180)
    """Rotation since the last keyframe that makes a new one, degrees."""
    max_interval_s: float = Field(5.0, gt=0)
    """Longest time between keyframes even when the vehicle stands still, seconds."""


class ImuNoiseConfig(StrictModel):
    """Continuous-time IMU noise (defaults: a MEMS IMU like the Husky's UM7 / Xsens MTi-30)."""

    accel_noise_density: float = Field(0.02, gt=0)
    """Accelerometer white noise, m/s^2/sqrt(Hz)."""
    gyro_noise_density: float = Field(0.002, gt=0)
    """Gyroscope white noise, rad/s/sqrt(Hz)."""
    accel_bias_random_walk: float = Field(1e-3, gt=0)
    """Accelerometer bias random walk, m/s^3/sqrt(Hz)."""
    gyro_bias_random_walk: float = Field(1e-4, gt=0)
    """Gyroscope bias random walk, rad/s^2/sqrt(Hz)."""
    integration_sigma: float = Field(1e-4, gt=0)
    """Position integration uncertainty of the preintegration, m/sqrt(Hz)."""
    gravity: float = Field(9.80665, gt=9.7, le=9.9)
    """Magnitude of gravity, m/s^2 (world z up; standard gravity, as the simulator uses)."""
    max_gap_s: float = Field(0.1, gt=0)
    """A gap between IMU samples longer than this makes the IMU factor of that interval skipped, seconds."""
    initial_bias_accel_sigma: float = Field(0.1, gt=0)
    """Prior sigma of the first accelerometer bias, m/s^2."""
    initial_bias_gyro_sigma: float = Field(0.01, gt=0)
    """Prior sigma of the first gyroscope bias, rad/s."""
    initial_velocity_sigma: float = Field(0.5, gt=0)
    """Prior sigma of the first velocity, m/s."""


class WheelNoiseConfig(StrictModel):
    """Skid-steer wheel odometry: tight forward and in yaw, loose sideways and vertically; slip grows with slope."""

    forward_sigma_per_m: float = Field(0.2, gt=0)
    """Forward translation sigma per metre travelled (fraction, m/m). Tracks slip 2-5 % *consistently*: the graph
    treats the slip as white noise, so the sigma must cover the bias (0.08 made the simulated loops worse than ICP alone)."""
    lateral_sigma_per_m: float = Field(0.3, gt=0)
    """Lateral translation sigma per metre travelled (m/m): skid steer slides sideways."""
    vertical_sigma_per_m: float = Field(0.3, gt=0)
    """Vertical translation sigma per metre travelled (m/m): wheels know nothing of terrain height."""
    yaw_sigma_per_rad: float = Field(0.05, gt=0)
    """Yaw sigma per radian turned (rad/rad)."""
    yaw_sigma_per_m: float = Field(0.05, gt=0)
    """Yaw sigma per metre travelled (rad/m)."""
    yaw_sigma_per_s: float = Field(0.005, ge=0)
    """Yaw sigma per second (rad/s): skid-steer yaw rate drifts even when standing."""
    roll_pitch_sigma_per_m: float = Field(0.10, gt=0)
    """Roll and pitch sigma per metre travelled (rad/m): planar odometry does not see them."""
    floor_sigma_m: float = Field(0.005, gt=0)
    """Smallest translation sigma, metres (keeps a standing vehicle's factor well conditioned)."""
    floor_sigma_rad: float = Field(0.002, gt=0)
    """Smallest rotation sigma, radians."""
    slope_slip_gain: float = Field(3.0, ge=0)
    """Translation sigmas grow by ``1 + gain * tan(slope)``: wheels slip on slopes (dimensionless)."""


class LandmarkConfig(StrictModel):
    """Trunk landmarks: measurement noise, association and life cycle."""

    sigma_xy_m: float = Field(0.05, gt=0)
    """Smallest sigma of a trunk-axis position measurement along the line of sight (range), metres (added to the
    detector's covariance). A one-sided arc places the axis poorly in range: the simulated mature loop's detections
    sit 0.75 cm too close (median) with a 2-4 cm spread."""
    sigma_tangential_m: float = Field(0.015, gt=0)
    """Smallest sigma of a trunk-axis position across the line of sight (bearing), metres. Unbiased and about 1 cm
    on the simulated mature loop."""
    max_range_m: float = Field(15.0, gt=0)
    """Trunks further than this from the sensor are ignored, metres."""
    gate_chi2: float = Field(9.21, gt=0)
    """Mahalanobis gate (chi-square, 2 dof; 9.21 = 99 %) for associating a detection to a landmark."""
    radius_tolerance_m: float = Field(0.05, gt=0)
    """Largest radius difference between a detection and its landmark, metres."""
    confirm_after: int = Field(3, ge=1)
    """Sightings (keyframes) before a tentative landmark is confirmed and enters the graph."""
    prune_after_keyframes: int = Field(10, ge=1)
    """A tentative landmark not confirmed within this many keyframes is dropped."""
    merge_distance_m: float = Field(0.15, gt=0)
    """Confirmed landmarks whose axes are closer than this are merged, metres."""
    radius_consensus: float = Field(0.5, ge=0.0, le=1.0)
    """Move each sighting's axis point away from the sensor by this share of its radius' shortfall from the
    landmark's consensus (the median radius of its sightings, this one included; a negative shortfall moves it
    closer), dimensionless. A circle fitted to the one side a keyframe sees errs in radius and in the range of its
    centre together (too small a circle sits too close), so the sightings of one stem from two passes disagree by
    their radius errors; full correction (1) over-corrects the sightings whose radius error is not that one-sided
    trade-off. 0.5 on the simulated loops (graph mode): young DBH RMSE 0.35 -> 0.32 cm (seed 1), mixed 0.35 -> 0.34,
    young seed 2 0.38 -> 0.33, maple 0.73 -> 0.71, mature 0.37 -> 0.39, APE within 0.05 cm (docs/slam-graph.md,
    "Young site: where the DBH excess sits"). 0: the sightings as detected."""
    submap_frames: int = Field(5, ge=1)
    """Frames accumulated into the local cloud that trunks are detected in."""
    submap_from_imu: bool = True
    """Place the local cloud's earlier frames by the IMU's motion to the keyframe (``slam.graph.imu.bridge_poses``
    between the optimised previous keyframe and the keyframe's guess), not by the front end's: the front end's
    frame-to-frame jitter (0.7 cm rms) misplaced those frames' points, which shifted every sighting of the keyframe
    by a common error (0.7 cm rms on the young loop) that the graph takes for a pose error (young / mixed / mature
    loop APE, medians of five replays: 0.62 / 0.93 / 0.81 -> 0.49 / 0.36 / 0.52 cm, docs/slam-graph.md). Frames
    without an IMU bridge keep the front end's motion."""
    detect_in_level_frame: bool = True
    """Detect trunks in the keyframe's gravity-level frame (the estimated roll and pitch removed), not its base
    frame: the detector takes z for the stems' direction, and on the young site's 30 % slope the base frame tilts
    them by 17 deg (half of the sightings then landed > 25 cm from any true stem)."""
    axis_point_at_origin_height: bool = True
    """Measure each trunk at its breast-height axis point moved vertically to the base's height, not at breast height:
    the sighting's world (x, y) then does not move with the keyframe's roll and pitch, through which the sightings'
    own errors (a range bias that differs between thin and thick stems) tilted the map on the mixed loop (APE 4.27 ->
    1.43 cm, docs/slam-graph.md). With IMU factors "vertically" is along the graph's vertical at the keyframe's
    initial guess, not the detection frame's z (without them it is that z): the detection frame carries the front
    end's tilt error (3 mrad rms on the young loop, the graph's 0.3), which times the sightings' heights above the
    base (up to 4 m on the young site's slope) moved them by up to 1-2 cm (young loop APE 1.32 -> 0.88 cm)."""


class LoopConfig(StrictModel):
    """Loop closure by matching trunk constellations (RANSAC over trunk pairs, 2D rigid transform)."""

    search_radius_m: float = Field(20.0, gt=0)
    """Old landmarks within this distance of the current position are candidates, metres."""
    min_keyframe_gap: int = Field(30, ge=1)
    """Only landmarks last seen at least this many keyframes ago count as 'old'."""
    min_inliers: int = Field(5, ge=3)
    """Inlier trunk pairs a closure needs."""
    inlier_tolerance_m: float = Field(0.25, gt=0)
    """A trunk is an inlier when the aligned positions are closer than this, metres."""
    max_rms_m: float = Field(0.15, gt=0)
    """Largest RMS position residual of the inliers of an accepted closure, metres."""
    ambiguity_ratio: float = Field(1.5, gt=1)
    """The best hypothesis must beat the best distinct one by this factor in inliers (regular plantations)."""
    ransac_iterations: int = Field(300, ge=10)
    """Trunk-pair hypotheses drawn per attempt."""
    max_correction_m: float = Field(10.0, gt=0)
    """Largest drift a closure may correct, metres (a larger shift is rejected as implausible)."""


class Isam2Config(StrictModel):
    """ISAM2 solver parameters."""

    relinearize_threshold: float = Field(0.1, gt=0)
    """Relinearise a variable when its delta exceeds this (tangent-space units: rad, m)."""
    relinearize_skip: int = Field(10, ge=1)
    """Check for relinearisation every this many updates (GTSAM's default)."""
    extra_iterations: int = Field(0, ge=0)
    """Extra ISAM2 updates without new factors after every keyframe."""
    loop_iterations: int = Field(3, ge=0)
    """Forced-relinearisation ISAM2 updates after a loop closure (the robust weights follow the residuals)."""
    window_s: float | None = Field(120.0, gt=0)
    """Keyframe states (X, V, B, Z) older than this, seconds, are marginalised (``ISAM2.marginalizeLeaves``, a
    quarter window at a time, so a state lives 1-1.25 windows); the landmarks, ``S(0)`` and ``D(0)`` stay, so a
    loop still closes on the old trunks, and a marginalised pose keeps its last estimate. Bounds the update time
    (the same trunks seen on every lap tie all the laps' poses together otherwise). The default holds one lap of
    the simulated plots (104-114 s at 1 m/s), which then come out as with full smoothing. ``null``: keep every
    state (full smoothing)."""
    final_batch: bool = True
    """When states were marginalised, take the final results (``GraphBackend.smooth``, called by ``Pipeline.finish``)
    from one batch Levenberg-Marquardt over every factor ever given to ISAM2, started from ISAM2's estimate and the
    marginalised states' last one: a loop longer than the window then corrects the whole trajectory, not only the
    poses still in the window. The live estimate keeps the window. On by default since the wheel-slip correction:
    APE lower on every run longer than the window (whole maple loop 1.04 -> 0.50 cm, exhaustive runs 3-16 % lower),
    DBH RMSE within 0.03 cm or better, for 3-25 s at the end (``docs/slam-graph.md``, "Young site: the keyframe's
    common shift is the deskew's wheel slip", "The final batch, now on"). ``false``: the window's result."""


class GraphConfig(StrictModel):
    """The GTSAM/ISAM2 back end: which factors, their noise and the landmark machinery."""

    use_icp: bool = True
    """Add the front end's scan-to-map registration as between factors."""
    use_wheel: bool = True
    """Add wheel-odometry between factors."""
    use_imu: bool = True
    """Add IMU preintegration (CombinedImuFactor) between keyframes."""
    use_landmarks: bool = True
    """Add trunk landmarks and their factors."""
    use_loop_closure: bool = True
    """Close loops by matching trunk constellations."""
    frames_from_imu: bool = True
    """Place the frames between two keyframes with the IMU's motion between their optimised poses
    (``slam.graph.imu.bridge_poses``), not with the front end's motion from the previous keyframe: the front end's
    poses jitter by about 5 mm from frame to frame (simulated young loop), which the keyframes' optimisation does not
    see (young / mixed / mature loop APE 0.88 / 1.40 / 1.39 -> 0.65 / 1.01 / 0.82 cm, DBH RMSE 1.04 / 1.19 / 0.94 ->
    0.78 / 0.79 / 0.50 cm). Frames after the last keyframe, and those of an interval without an IMU factor, keep the
    front end's motion."""
    icp_information_scale: float = Field(0.1, gt=0, le=1)
    """Scale on the front end's ICP information (ICP information is known to be overconfident)."""
    icp_factor: Literal["drift", "between"] = "between"
    """How the front end's poses enter the graph. ``between`` (default): consecutive poses give a between factor,
    which treats the step errors as independent. ``drift``: each keyframe's scan-to-map pose is an absolute
    measurement in the front end's map frame ``Z(k)``, with white noise from the registration's information, and
    that frame drifts as a slow random walk (``icp_drift_*``); it models the step errors' correlation (lag-1
    autocorrelation -0.5 to -0.9 on the simulated young loop) but, with a front end whose heading drifts steadily
    (0.05 deg/m in ``bench/graph_perf.py``'s 15-minute drive), its position error grows with time (0.35 m median
    against 0.03 m). With trunks detected in the level frame both give the same APE on the simulated young and
    mature loops (0.80 / 0.80 cm and 1.44 / 1.48 cm), so ``between`` is the default."""
    icp_drift_sigma_m_per_sqrt_m: float = Field(0.005, gt=0)
    """Random walk of the front end's map frame in translation, m per sqrt(m travelled) (0.005: 5 cm per 100 m)."""
    icp_drift_sigma_rad_per_sqrt_m: float = Field(0.003, gt=0)
    """Random walk of the front end's map frame in rotation, rad per sqrt(m travelled) (0.003: 1.7 deg per 100 m).
    Tighter follows a good front end better without landmarks (young loop, ICP + IMU + wheels: APE 0.99 cm at
    0.001, 1.93 cm at 0.003; with landmarks 0.77 and 0.80) but cannot follow a front end that drifts 0.3 deg/m
    (the synthetic test loops) to its loop closure."""
    icp_drift_floor_m: float = Field(0.001, gt=0)
    """Smallest translation sigma of one keyframe step of that random walk, metres (radians: a fifth of it)."""
    estimate_icp_scale: bool = True
    """The ICP factors share one translation scale ``S(0)`` that the graph estimates: scan-to-map ICP
    under-estimates translation by ~0.1-0.2 % (the simulated mature loop), a bias that white between factors
    cannot absorb and that thins every stem seen from both sides. Trunk sightings observe the scale: ``S(0)``
    enters the graph with the first confirmed landmark (never from wheel odometry alone, which slips)."""
    icp_scale_sigma: float = Field(0.01, gt=0, le=0.5)
    """Prior sigma of that scale around 1 (dimensionless)."""
    estimate_trunk_range_bias: bool = True
    """Trunk sightings share one range bias ``D(0)`` (m, along the line of sight) that the graph estimates: the
    one-sided arc a keyframe sees gives too small a radius and an axis too close (0.75 cm, simulated mature loop)."""
    trunk_range_bias_prior_m: float = Field(0.0, ge=-0.1, le=0.1)
    """Prior mean of that range bias, metres (a detector calibration; positive: axes reported too close)."""
    trunk_range_bias_sigma_m: float = Field(0.02, gt=0)
    """Prior sigma of that range bias, metres."""
    icp_min_sigma_m: float = Field(0.01, gt=0)
    """Floor on the ICP translation sigma per keyframe step, metres."""
    icp_min_sigma_rad: float = Field(0.002, gt=0)
    """Floor on the ICP heading (yaw) sigma per keyframe step, radians: a front end's heading drifts, and landmarks
    and loop closures correct it only if the ICP factors leave it room."""
    icp_min_sigma_tilt_rad: float = Field(0.00025, gt=0)
    """Floor on the ICP roll and pitch sigma per keyframe step, radians. Scan-to-map ICP holds the tilt on the ground
    it sees everywhere; a looser floor lets the IMU's accelerometer bias tilt the graph, and the tilt integrates into
    height, the more so with more keyframe steps per metre (whole maple loop with 0.5 m keyframes: APE 1.96 cm at
    2 mrad, 0.87 cm at 0.25 mrad, nearly all of it height; ``docs/slam-graph.md``, "The ICP factors' tilt floor")."""
    fallback_sigma_m: float = Field(1.0, gt=0)
    """Sigma of the weak link used when no sensor constrains a keyframe step, metres (and radians)."""
    stem_alignment: bool = True
    """At the end of a run, refine the optimised poses on the map's own stems before the map DBH
    (``slam.stem_alignment``): every map point at breast height measures its scan's placement against one circle per
    stem, and a smooth planar correction of the trajectory (x, y, yaw, knots 1 s apart) is fitted with the stems. The
    graph leaves a few millimetres of relative error between the scans that see a stem, which blurs thin stems (young
    loop, four seeds, on the trees both maps score: 1.19 -> 0.98 times the truth-pose map's DBH RMSE; mature loop
    0.39 -> 0.31 cm; ``docs/slam-graph.md``). The map is built from the refined poses (``map_trajectory.tum``); the
    trajectory stays the graph's. Needs the map's hit counts; skipped (``stem_alignment_skipped`` in the stats)
    without them or with fewer than 3 stems."""
    own_process: bool = True
    """Run the back end and the map stage in a process of their own (``slam.graph.remote``), so the front end
    goes on with the next scans while a keyframe is detected and optimised and the last scan is mapped; every
    output is the same as in one process. The poses and tree changes each scan reports then lag a few frames
    behind the graph. Turn it off on a one-core machine."""
    robust_kernel: Literal["huber", "cauchy"] = "cauchy"
    """Robust kernel of landmark and loop factors."""
    robust_width: float = Field(2.0, gt=0)
    """Kernel width in whitened units (sigmas)."""
    keyframe: KeyframeConfig = KeyframeConfig()
    imu: ImuNoiseConfig = ImuNoiseConfig()
    wheel: WheelNoiseConfig = WheelNoiseConfig()
    landmark: LandmarkConfig = LandmarkConfig()
    loop: LoopConfig = LoopConfig()
    isam2: Isam2Config = Isam2Config()
