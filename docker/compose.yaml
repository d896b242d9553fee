# docker compose -f docker/compose.yaml up --build
# The eclipse/zenoh router listens on 7447; the treeslam service joins it as a client.
# Feed it (rmw_zenoh or zenoh-bridge-ros2dds) and query it through the router:
#   treeslam trees --connect tcp/localhost:7447 --near 0 0 --radius 15
services:
  router:
    image: eclipse/zenoh:1.10.2  # the Zenoh release of the eclipse-zenoh Python package
    restart: unless-stopped
    ports:
      - "7447:7447"
    environment:
      RUST_LOG: info

  treeslam:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: treeslam-service
    restart: unless-stopped
    depends_on:
      - router
    command: ["--config", "/etc/treeslam/service.yaml"]
    volumes:
      - ./service.yaml:/etc/treeslam/service.yaml:ro
      - treeslam-state:/var/lib/treeslam
    stop_grace_period: 40s

volumes:
  treeslam-state:
