# Config the compose file mounts at /etc/treeslam/service.yaml: the service is a
# Zenoh client of the eclipse/zenoh router (service name "router" in compose.yaml);
# harvesters and query clients connect to the router on port 7447.
service:
  vehicle: husky
  session:
    mode: client
    connect: ["tcp/router:7447"]
    multicast_scouting: false
  input:
    key_style: bridge_ros2dds
  state:
    dir: /var/lib/treeslam
    checkpoint_interval_s: 5.0
