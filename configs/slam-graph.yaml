# The factor-graph back end (section `slam.graph`), every key at its default, with `slam.mode: graph`.
# Units: metres, seconds, radians; degrees where the name says _deg. Each key is documented in slam/graph/config.py.
#   treeslam map BAG --out DIR --config configs/slam-graph.yaml
# Ablations: set use_wheel / use_imu / use_landmarks / use_loop_closure to false.
slam:
  mode: graph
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
