# Noise-free sensors: perfect ranges, no dropouts, an ideal IMU and odometry without slip or drift.
# For checking a pipeline against the simulator's exact ground truth:
#   .venv/bin/treeslam simulate --config configs/sim-quiet.yaml --site mature --duration 20 --out runs/quiet
sim:
  lidar: {range_sigma_m: 0.0, dropout_probability: 0.0}
  imu: {gyro_noise_density: 0.0, accel_noise_density: 0.0, gyro_bias_random_walk: 0.0,
        accel_bias_random_walk: 0.0, gyro_bias_sigma: 0.0, accel_bias_sigma: 0.0}
  odom: {slip_flat: 0.0, slip_per_slope: 0.0, yaw_rate_scale_error: 0.0, yaw_drift_rad_s: 0.0,
         speed_noise_m_s: 0.0, yaw_rate_noise_rad_s: 0.0}
