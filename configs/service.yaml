# treeslam serve --config configs/service.yaml
# The embedded default: a Zenoh peer (no router needed) listening on port 7447,
# inputs on zenoh-bridge-ros2dds keys (the ROS topic without its leading slash),
# outputs under treeslam/husky, crash-safe state in ./state.
service:
  vehicle: husky
  session:
    mode: peer
    listen: ["tcp/0.0.0.0:7447"]
    multicast_scouting: true
  input:
    key_style: bridge_ros2dds
    max_payload_bytes: 16777216
  queues:
    lidar_ring: 10
    sync_timeout_s: 0.25
  state:
    dir: state
    checkpoint_interval_s: 5.0
