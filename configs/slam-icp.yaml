# The ICP-only mode with our deskewing and IMU/odometry fusion (no factor graph).
#   treeslam map BAG --out DIR --config configs/slam-icp.yaml
slam:
  mode: icp
