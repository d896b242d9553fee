# ROS 2 Jazzy/Humble nodes running rmw_zenoh_cpp publish on
#   <domain>/<topic>/<pkg>::msg::dds_::<Type>_/<type hash>
# (e.g. 0/velodyne_points/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_...); the service
# subscribes with ** for the hash. rmw_zenoh routes through its zenohd router
# (default tcp/localhost:7447), so the service joins it in client mode.
# Payloads are plain CDR (4-byte encapsulation header + body); rmw_zenoh's
# attachment (sequence number, source timestamp, GID) is not needed and is ignored.
service:
  vehicle: husky
  session:
    mode: client
    connect: ["tcp/127.0.0.1:7447"]
    multicast_scouting: false
  input:
    key_style: rmw_zenoh
    ros_domain_id: 0
  state:
    dir: state
