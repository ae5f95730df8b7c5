# docker/compose.yaml: the demo's wiring in real time, detections over MQTT (docs/gcs.md).
sim:
  mqtt:
    topic: persense/detections/{target_id}   # the daemon's {prefix}/detections/{target}
gcs:
  detection_sources: [mqtt]    # the camera's MAVLink reports are not fused twice
  wait_for_camera: false       # real time: the camera reports sightings only
  mqtt:
    host: mosquitto
    port: 1883
  http:
    token_file: /run/secrets/console_token   # compose's secret console_token (docker/console.token)
