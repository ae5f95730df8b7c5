# mosquitto, the simulator and the daemon, wired as `persense demo` but in real time and with
# detections over MQTT (tests/gcs/test_docker.py checks these commands against the ones the
# tests run, and that the file has the ports, volume and healthchecks below).
#
# From the host: MQTT on 127.0.0.1:1883 (status, operator commands: docs/gcs.md), and the
# simulator's observer link on UDP 127.0.0.1:14560 for QGroundControl (add a UDP link with
# server 127.0.0.1:14560) or `mavproxy.py --master=udpout:127.0.0.1:14560`. The tlog, the
# truth log and the status file stay in the volume persense-data across `docker compose down`
# (`docker compose down -v` deletes them).
#
# The operator's console on http://127.0.0.1:8080/ (docs/gcs.md): the daemon serves it on
# the container's address, which needs a token file (docs/security.md). Make it first, readable
# by the image's user (uid 10001):
#   python3 -c 'import secrets; print(secrets.token_urlsafe(24))' > docker/console.token
#   chmod 644 docker/console.token
# then open http://127.0.0.1:8080/ and give the page that token.
services:
  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto-no-auth.conf"]
    ports: ["127.0.0.1:1883:1883"]
    healthcheck:
      test: ["CMD", "mosquitto_sub", "-h", "127.0.0.1", "-t", "$$SYS/broker/uptime",
             "-C", "1", "-W", "3"]
      interval: 5s
      timeout: 5s
      retries: 6
  gcs:
    build: {context: .., dockerfile: docker/Dockerfile}
    depends_on:
      mosquitto: {condition: service_healthy}
    command: ["gcs", "--config", "/opt/persense/configs/docker.yaml",
              "--mavlink", "udpin:0.0.0.0:14551", "--tlog", "/var/lib/persense/gcs.tlog",
              "--vehicles", "1,2",
              "--status-file", "/var/lib/persense/status.json", "--mqtt", "mosquitto:1883",
              "--http", "0.0.0.0:8080"]
    ports: ["127.0.0.1:8080:8080"]  # the console, on the host's loopback only
    secrets: [console_token]
    volumes: ["persense-data:/var/lib/persense"]
    healthcheck:
      # Healthy while the daemon rewrites its status file (once a second).
      test: ["CMD", "python", "-c", "import json, sys, time; d = json.load(open('/var/lib/persense/status.json')); sys.exit(time.time() - d['time_unix'] > 10)"]
      interval: 5s
      timeout: 5s
      retries: 6
  sim:
    build: {context: .., dockerfile: docker/Dockerfile}
    depends_on:
      gcs: {condition: service_healthy}
      mosquitto: {condition: service_healthy}
    command: ["sim", "--config", "/opt/persense/configs/docker.yaml", "--uavs", "2",
              "--behaviour", "traffic_rules", "--seed", "1", "--duration", "300",
              "--mavlink", "udpout:gcs:14551", "--truth-log", "/var/lib/persense/truth.csv",
              "--initial-mode", "15", "--cue", "--speed", "1",
              "--mavlink", "udpin:0.0.0.0:14560", "--mqtt", "mosquitto:1883"]
    ports: ["127.0.0.1:14560:14560/udp"]
    volumes: ["persense-data:/var/lib/persense"]
    healthcheck:
      # Healthy while the truth log grows (one row per UAV and step, flushed every step).
      test: ["CMD", "python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/var/lib/persense/truth.csv') > 10)"]
      interval: 5s
      timeout: 5s
      retries: 6
volumes:
  persense-data:
secrets:
  console_token:
    file: ./console.token  # docker/console.token, made as above (gitignored)
