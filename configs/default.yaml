# treeslam effective config. `treeslam config` prints it; configs/default.yaml is its output
# with no --config. Units: metres, seconds, radians unless a key says _deg or _cm.
sensors:
  topics:
    lidar: /velodyne_points
    imu: /imu/data
    odom: /odometry/wheel
  base_frame: base_link
  lidar_frame: velodyne
  imu_frame: imu_link
  lidar:
    xyz:
    - 0.0
    - 0.0
    - 0.9
    rpy_deg:
    - 0.0
    - 0.0
    - 0.0
  imu:
    xyz:
    - 0.0
    - 0.0
    - 0.2
    rpy_deg:
    - 0.0
    - 0.0
    - 0.0
  use_tf_static: true
sim:
  site: mature
  trajectory: loop
  speed_m_s: 0.5
  seed: 1
  duration_s: null
  start_stamp_s: 1700000000.0
  lidar:
    rate_hz: 10.0
    azimuth_step_deg: 0.16
    min_range_m: 1.0
    max_range_m: 100.0
    range_sigma_m: 0.02
    dropout_probability: 0.02
  imu:
    rate_hz: 200.0
    gyro_noise_density: 0.000175
    accel_noise_density: 0.00059
    gyro_bias_random_walk: 2.0e-05
    accel_bias_random_walk: 0.0001
    gyro_bias_sigma: 0.001
    accel_bias_sigma: 0.02
  odom:
    rate_hz: 50.0
    slip_flat: 0.02
    slip_per_slope: 0.5
    yaw_rate_scale_error: 0.04
    yaw_drift_rad_s: 0.003
    speed_noise_m_s: 0.01
    yaw_rate_noise_rad_s: 0.005
dbh:
  breast_height_m: 1.3
  slice_thickness_m: 0.6
  n_cyls: 5
  q: 20
  ransac_eps_m: 0.02
  ransac_iterations: 100
  axis: A_N
  cylinder: C_NLS
  voting: V_median
  circle: hyper
  normals_weight: 1.0
  nls_iterations: 15
  min_points_per_cylinder: 8
  max_points_per_cylinder: 400
  max_dbh_m: 2.0
  min_cylinder_share: 0.5
  model_error_ratio: 0.3
  out_of_roundness: 0.0175
  surface_noise_m: 0.015
  noise_correction: true
  range_noise_m: null
  noise_min_gap_deg: 60.0
  max_tilt_deg: 35.0
  max_cylinder_spread: 0.25
  continuity_filter: true
  tape_correction: true
  bark_visibility: 0.125
  seed: 0
  ground:
    cell_m: 1.0
    percentile: 2.0
    max_step_m: 0.3
  segment:
    band_min_m: 1.0
    band_max_m: 2.0
    cluster_cell_m: 0.05
    min_radius_m: 0.02
    max_radius_m: 0.5
    min_points: 30
    n_sub_bands: 4
    min_arc_deg: 60.0
    max_residual_ratio: 0.25
    max_points: 150
slam:
  mode: graph
  deskew: true
  odom_slip_window: 20
  min_range: 1.0
  max_range: 60.0
  registration_voxel: 0.4
  map_voxel: 0.02
  local_map_voxel: 0.3
  local_map_radius: 40.0
  local_map_rebuild_scans: 10
  max_correspondence_distance: 1.0
  max_iterations: 30
  min_inlier_fraction: 0.3
  min_points: 200
  max_jump_translation: 0.5
  max_jump_rotation_deg: 5.0
  max_condition_number: 100000.0
  max_consecutive_fallbacks: 10
  num_threads: 1
  map_update_every: 1
  map_max_range: 30.0
  map_revisit_s: 30.0
  graph:
    use_icp: true
    use_wheel: true
    use_imu: true
    use_landmarks: true
    use_loop_closure: true
    frames_from_imu: true
    icp_information_scale: 0.1
    icp_factor: between
    icp_drift_sigma_m_per_sqrt_m: 0.005
    icp_drift_sigma_rad_per_sqrt_m: 0.003
    icp_drift_floor_m: 0.001
    estimate_icp_scale: true
    icp_scale_sigma: 0.01
    estimate_trunk_range_bias: true
    trunk_range_bias_prior_m: 0.0
    trunk_range_bias_sigma_m: 0.02
    icp_min_sigma_m: 0.01
    icp_min_sigma_rad: 0.002
    icp_min_sigma_tilt_rad: 0.00025
    fallback_sigma_m: 1.0
    stem_alignment: true
    own_process: true
    robust_kernel: cauchy
    robust_width: 2.0
    keyframe:
      distance_m: 0.5
      angle_deg: 15.0
      max_interval_s: 5.0
    imu:
      accel_noise_density: 0.02
      gyro_noise_density: 0.002
      accel_bias_random_walk: 0.001
      gyro_bias_random_walk: 0.0001
      integration_sigma: 0.0001
      gravity: 9.80665
      max_gap_s: 0.1
      initial_bias_accel_sigma: 0.1
      initial_bias_gyro_sigma: 0.01
      initial_velocity_sigma: 0.5
    wheel:
      forward_sigma_per_m: 0.2
      lateral_sigma_per_m: 0.3
      vertical_sigma_per_m: 0.3
      yaw_sigma_per_rad: 0.05
      yaw_sigma_per_m: 0.05
      yaw_sigma_per_s: 0.005
      roll_pitch_sigma_per_m: 0.1
      floor_sigma_m: 0.005
      floor_sigma_rad: 0.002
      slope_slip_gain: 3.0
    landmark:
      sigma_xy_m: 0.05
      sigma_tangential_m: 0.015
      max_range_m: 15.0
      gate_chi2: 9.21
      radius_tolerance_m: 0.05
      confirm_after: 3
      prune_after_keyframes: 10
      merge_distance_m: 0.15
      radius_consensus: 0.5
      submap_frames: 5
      submap_from_imu: true
      detect_in_level_frame: true
      axis_point_at_origin_height: true
    loop:
      search_radius_m: 20.0
      min_keyframe_gap: 30
      min_inliers: 5
      inlier_tolerance_m: 0.25
      max_rms_m: 0.15
      ambiguity_ratio: 1.5
      ransac_iterations: 300
      max_correction_m: 10.0
    isam2:
      relinearize_threshold: 0.1
      relinearize_skip: 10
      extra_iterations: 0
      loop_iterations: 3
      window_s: 120.0
      final_batch: true
service:
  vehicle: husky
  prefix: null
  session:
    mode: peer
    listen: []
    connect: []
    multicast_scouting: true
    zenoh_config: {}
  input:
    key_style: bridge_ros2dds
    ros_domain_id: 0
    ros_liveliness: true
    ros_node_name: treeslam
    ros_namespace: /
    lidar_key: null
    imu_key: null
    odom_key: null
    max_payload_bytes: 16777216
  queues:
    lidar_ring: 10
    inertial_warn_depth: 20000
    sync_timeout_s: 0.25
  state:
    dir: null
    checkpoint_interval_s: 5.0
  live_trees_interval_s: 10.0
  query_limit: 10000
