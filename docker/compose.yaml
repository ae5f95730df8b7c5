# mosquitto, the simulator and the daemon, wired as `persense demo` but with detections over
# MQTT (tests/gcs/test_docker.py checks these commands against the ones the tests run).
services:
  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto-no-auth.conf"]
  gcs:
    build: {context: .., dockerfile: docker/Dockerfile}
    depends_on: [mosquitto]
    command: ["gcs", "--config", "/opt/persense/configs/docker.yaml",
              "--mavlink", "udpin:0.0.0.0:14550", "--tlog", "/var/lib/persense/gcs.tlog",
              "--vehicles", "1,2", "--evaluation-seed", "1",
              "--evaluation-behaviour", "traffic_rules", "--mqtt", "mosquitto:1883"]
  sim:
    build: {context: .., dockerfile: docker/Dockerfile}
    depends_on: [gcs, mosquitto]
    command: ["sim", "--config", "/opt/persense/configs/docker.yaml", "--uavs", "2",
              "--behaviour", "traffic_rules", "--seed", "1", "--duration", "300",
              "--mavlink", "udpout:gcs:14550", "--truth-log", "/var/lib/persense/truth.csv",
              "--initial-mode", "15", "--cue", "--speed", "1", "--mqtt", "mosquitto:1883"]
