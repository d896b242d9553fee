"""Forest and sensor simulator: tapered stems, terrain, HDL-32 ray casting, IMU, wheel odometry, ROS bags."""
