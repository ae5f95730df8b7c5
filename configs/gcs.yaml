# persense gcs: the ground-control daemon (docs/gcs.md).
# The map, planner (dt, altitudes, R_min, sensor) and vehicle sections are those of
# configs/paper.yaml, whose values are also the embedded defaults: the daemon plans on the
# map the simulator flies in.
#
# This is the demo's configuration: unsigned MAVLink, an anonymous broker without TLS, a link
# listening on every address. The daemon logs one "UNPROTECTED:" warning for each at
# start-up. For real aircraft start from configs/gcs-secure.yaml (docs/security.md).

gcs:
  mavlink: [udpin:127.0.0.1:14551]   # `persense sim` sends here; 14550 stays QGroundControl's
  forward: []                  # other ground stations, e.g. [udpout:127.0.0.1:14550]: they get
                               # the vehicles' frames and their commands go to the vehicles
  forward_rate: 50.0           # frames/s a forward may send to the vehicles; more are dropped
  profile: auto                # auto (from HEARTBEAT.autopilot) | ardupilot | px4 | position
  vehicles: [1, 2]             # expected sysids; the i-th flies at planner.uav.altitudes[i]
  link_timeout: 3.0            # s without a message: out of planning (logged)
  heartbeat_hz: 1.0            # the GCS HEARTBEAT
  streams:                     # MAV_CMD_SET_MESSAGE_INTERVAL requests, Hz
    GLOBAL_POSITION_INT: 4.0
    ATTITUDE: 10.0
    VFR_HUD: 2.0
    SYSTEM_TIME: 1.0
    HEARTBEAT: 1.0
    EXTENDED_SYS_STATE: 1.0    # landed_state: a vehicle on the ground leaves planning
  step_grace: 0.25             # s (shell clock) a step waits for every vehicle's report
  wait_for_camera: true        # a step also waits for each CAMERA_TRACKING_GEO_STATUS
  setpoint_resend: 1.5         # s of vehicles' time; ArduPlane drops a forced roll after 3 s
  px4_stream_hz: 10.0          # PX4 OFFBOARD setpoint stream (>= 5 Hz)
  command_timeout: 1.0         # s per COMMAND_ACK wait
  command_attempts: 3
  detection_max_age: 5.0       # s behind the newest telemetry: an MQTT detection is stale
  detection_max_future: 2.0    # s ahead of the newest telemetry: an MQTT detection is refused
  detection_sources: [mavlink]  # CAMERA_TRACKING_GEO_STATUS; [mqtt] for a vision pipeline
                               # (both: a sighting sent both ways is fused once, counted)
  target_id: 1                 # the one target tracked; MQTT detections of others are refused
  safe_mode: loiter            # on exit and pause
  point_camera: true           # camera mount at the target estimate (DO_SET_ROI_LOCATION)
  planner_seed: 0
  tlog_dir: runs               # gcs-<time>.tlog; a taken name becomes gcs-<time>-1.tlog, ...
  tlog_max_bytes: 67108864     # 64 MiB per segment
  tlog_buffer_bytes: 16777216  # 16 MiB of records kept while the tlog cannot be written
  mqtt:
    host: null                 # e.g. 127.0.0.1; null: no broker
    port: 1883
    prefix: persense           # {prefix}/detections/{target}, {prefix}/cmd, {prefix}/status
    target: "+"                # topic level subscribed to: + or gcs.target_id
    status_hz: 1.0
    max_payload: 4096          # bytes; a larger detection or command is refused unread
    reconnect_initial: 0.5     # s, first reconnect delay (doubled, jittered) ...
    reconnect_max: 10.0        # s ... up to this
    client_id: null            # MQTT client identifier; null: the client library's
    username: null             # null: anonymous (docs/security.md)
    password_file: null        # first line is the password; needs username
    tls_ca: null               # CA certificate (PEM) of the broker; null: no TLS
    tls_cert: null             # client certificate and ...
    tls_key: null              # ... its key, for brokers that require one (need tls_ca)
  geofence:
    polygon: null              # [[x, y], ...] map frame, m; null: the map's extent + margin
    margin: 1000.0             # m
    min_altitude: 60.0         # m above home
    min_separation: 10.0       # m; each UAV flies its own altitude at least this far apart
    building_clearance: 10.0   # m; each UAV's altitude at least this far above the tallest building
    buffer: null               # m a planned path stays inside the boundary; null: 2 R_min
  signing:                     # MAVLink 2 signing of every link (docs/security.md)
    key_file: null             # passphrase file (first line); null: unsigned links
    accept_unsigned: false     # with a key, also act on unsigned packets
    unsigned_message_ids: []   # accepted unsigned anyway, e.g. [109] for SiK RADIO_STATUS
    link_id: 0                 # the link id in our signatures
  http:                        # the operator's console in the browser (docs/gcs.md)
    bind: null                 # HOST:PORT (or PORT, on 127.0.0.1); null: no console; --http sets it
    token_file: null           # token file (first line); null: a token made at start, logged once
    push_hz: 10.0              # state frames per second to each page (5..60)
