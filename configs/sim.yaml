# persense sim: defaults of the MAVLink simulator (docs/simulator.md).
# The map, planner (dt, altitudes, sensor), vehicle and scenario sections are those of
# configs/paper.yaml, whose values are also the embedded defaults.

sim:
  uavs: 2
  behaviour: traffic_rules
  seed: 1
  autopilot: ardupilot         # ardupilot (ArduPlane 4.5 GUIDED) | px4 (OFFBOARD)
  mavlink:                     # every output carries every vehicle
    - udpout:127.0.0.1:14551   # persense gcs listens here (gcs.mavlink)
    - udpout:127.0.0.1:14550   # QGroundControl / MAVProxy listen here: watch beside the daemon
  speed: 1.0                   # simulated seconds per wall second (real-time mode)
  duration: 3600.0             # simulated seconds
  lockstep_timeout: 2.0        # wall seconds a lockstep step waits for the setpoints
  mqtt:                        # detections as JSON (docs/simulator.md); --mqtt HOST:PORT
    host: null                 # null: not published
    port: 1883
    topic: persense/detections/{target_id}   # the daemon's {prefix}/detections/{target}
    qos: 0
    client_id: null
    username: null             # docs/security.md: the vision pipeline's account
    password_file: null        # first line is the password
    tls_ca: null               # CA certificate: connect with TLS
    tls_cert: null             # client certificate and key, when the broker asks for one
    tls_key: null
    queue: 1000                # detections kept while the broker is away
    reconnect_initial: 0.5     # s, doubling up to reconnect_max, jittered
    reconnect_max: 10.0
  camera:
    rate_hz: null              # null: one frame per planner dt (the campaign's rate)
    sigma: null                # null: planner.sensor.sigma (m, 1 sigma per axis)
    sigma_alt: 2.0             # m
    sigma_vel: 0.5             # m/s per axis
    range: null                # null: planner.sensor.range (m)
    fov_deg: null              # null: sees all around (the paper's camera); degrees: a cone
                               # about the mount's line of sight (the ROI, else straight down)
  rates:                       # Hz; ArduPlane-like SRn_ stream rates
    HEARTBEAT: 1.0
    SYS_STATUS: 1.0
    SYSTEM_TIME: 1.0
    GPS_RAW_INT: 2.0
    ATTITUDE: 4.0
    GLOBAL_POSITION_INT: 4.0
    VFR_HUD: 2.0
    HOME_POSITION: 0.2
    EXTENDED_SYS_STATE: 1.0
    GIMBAL_DEVICE_ATTITUDE_STATUS: 1.0   # the camera mount's pointing (ROI, else nadir)
