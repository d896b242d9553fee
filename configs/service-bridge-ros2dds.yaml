# ROS 2 over DDS bridged by zenoh-bridge-ros2dds: each topic /a/b is routed on key a/b
# (no namespace set on the bridge). The bridge runs as a router on tcp/7447;
# the service connects to it as a client.
service:
  vehicle: husky
  session:
    mode: client
    connect: ["tcp/127.0.0.1:7447"]
    multicast_scouting: false
  input:
    key_style: bridge_ros2dds
  state:
    dir: state
