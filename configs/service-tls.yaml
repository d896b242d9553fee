# TLS and access control are Zenoh's own settings, passed through unchanged
# (service.session.zenoh_config: key path -> value, merged with Config.insert_json5).
service:
  vehicle: husky
  session:
    mode: client
    connect: ["tls/router.forest.local:7447"]
    multicast_scouting: false
    zenoh_config:
      transport/link/tls/root_ca_certificate: /etc/treeslam/tls/ca.pem
      transport/link/tls/connect_certificate: /etc/treeslam/tls/client.pem
      transport/link/tls/connect_private_key: /etc/treeslam/tls/client-key.pem
      transport/link/tls/enable_mtls: true
  state:
    dir: /var/lib/treeslam
