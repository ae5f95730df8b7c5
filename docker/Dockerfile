# persense: the simulator and the ground-control daemon (one image, two commands).
FROM python:3.11-slim
RUN useradd --create-home --uid 10001 persense
WORKDIR /opt/persense
COPY pyproject.toml README.md ./
COPY planner planner
COPY gcs gcs
COPY sim_bridge sim_bridge
COPY configs configs
RUN pip install --no-cache-dir . && mkdir -p /var/lib/persense && chown persense /var/lib/persense
USER persense
WORKDIR /var/lib/persense
ENTRYPOINT ["python", "-m", "gcs.cli"]
CMD ["gcs", "--config", "/opt/persense/configs/gcs.yaml"]
