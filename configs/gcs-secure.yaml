# persense gcs, protected: a starting point for flying real aircraft (docs/security.md).
#
#   persense keys --out keys            # signing key, broker passwords, ACL, TLS files
#   mosquitto -c keys/mosquitto.conf    # the broker: TLS only, no anonymous clients, the ACL
#   persense gcs --config configs/gcs-secure.yaml
#
# The paths below are relative to the directory the daemon is started from (the one that
# holds keys/). Every value not given here is that of configs/gcs.yaml. Started like this
# the daemon logs no "UNPROTECTED:" warning.

gcs:
  # Loopback: a MAVLink router or a radio's serial port (/dev/ttyUSB0,57600) on this host.
  # A link listening on another address is logged as unprotected at start-up.
  mavlink: [udpin:127.0.0.1:14551]
  vehicles: [1, 2]
  detection_sources: [mavlink]   # the cameras' own reports, on signed links
  target_id: 1
  signing:
    key_file: keys/signing.key   # the vehicles and persense sim --signing-key use the same
    accept_unsigned: false
  mqtt:
    host: 127.0.0.1
    port: 8883
    client_id: persense-gcs      # the broker makes it the username (use_username_as_clientid)
    username: persense-gcs
    password_file: keys/persense-gcs.pass
    tls_ca: keys/ca.crt
    tls_cert: keys/client.crt
    tls_key: keys/client.key
  http:
    # The console's token (persense gcs --config configs/gcs-secure.yaml --http 8080); behind
    # a TLS proxy to reach it from another host (docs/security.md, "The operator's console").
    token_file: keys/console.token
