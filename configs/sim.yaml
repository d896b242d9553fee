# treeslam simulate: every simulator key with its default (units: metres, seconds, radians unless named).
#   .venv/bin/treeslam simulate --config configs/sim.yaml --out runs/sim-mature
# Command-line flags (--site, --trajectory, --seed, --duration, --speed) override the sim keys below.
sensors:
  topics:                       # default ROS topic names written into the bag
    lidar: /velodyne_points     # sensor_msgs/PointCloud2: x y z intensity (float32), ring (uint16), time (float32, s after header.stamp)
    imu: /imu/data              # sensor_msgs/Imu (no orientation: orientation_covariance[0] = -1)
    odom: /odometry/wheel       # nav_msgs/Odometry, odom -> base_link
  # /tf_static (tf2_msgs/TFMessage) always holds base_link->velodyne and base_link->imu_link
  base_frame: base_link
  lidar_frame: velodyne
  imu_frame: imu_link
  lidar: {xyz: [0.0, 0.0, 0.9], rpy_deg: [0.0, 0.0, 0.0]}   # lidar in the base frame (mast)
  imu: {xyz: [0.0, 0.0, 0.2], rpy_deg: [0.0, 0.0, 0.0]}     # IMU in the base frame
sim:
  site: mature                  # young | mixed | mature | maple | maple-leafoff
  trajectory: loop              # loop | exhaustive (loop plus two crossings of the middle)
  speed_m_s: 0.5                # cruise speed, 0.1 to 2.0
  seed: 1                       # seeds the site and every sensor's noise
  duration_s: null              # null: one full lap (the loop closes); else seconds (> 0)
  start_stamp_s: 1700000000.0   # ROS time of the first sample
  lidar:                        # Velodyne HDL-32E
    rate_hz: 10.0
    azimuth_step_deg: 0.16      # 2250 firings x 32 lasers = 72000 rays per scan
    min_range_m: 1.0
    max_range_m: 100.0
    range_sigma_m: 0.02
    dropout_probability: 0.02   # doubled at grazing incidence (cos < 0.2)
  imu:                          # Xsens MTi-30 class
    rate_hz: 200.0
    gyro_noise_density: 0.000175    # rad/s/sqrt(Hz)
    accel_noise_density: 0.00059    # m/s^2/sqrt(Hz)
    gyro_bias_random_walk: 2.0e-05  # rad/s^2/sqrt(Hz)
    accel_bias_random_walk: 0.0001  # m/s^3/sqrt(Hz)
    gyro_bias_sigma: 0.001          # turn-on bias, rad/s
    accel_bias_sigma: 0.02          # turn-on bias, m/s^2
  odom:                         # Husky-like skid steer
    rate_hz: 50.0               # 20 to 50
    slip_flat: 0.02             # encoders overstate distance by 2 % on flat ground
    slip_per_slope: 0.5         # ... plus 0.5 x slope (rise/run) along the heading
    yaw_rate_scale_error: 0.04
    yaw_drift_rad_s: 0.003
    speed_noise_m_s: 0.01
    yaw_rate_noise_rad_s: 0.005
