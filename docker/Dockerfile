# persense: the simulator and the ground-control daemon (one image, two commands).
# It installs from the same hashed locks as `make demo` (requirements/), so the image runs the
# versions the tests ran.
FROM python:3.11-slim
RUN useradd --create-home --uid 10001 persense
WORKDIR /opt/persense
COPY requirements requirements
RUN pip install --no-cache-dir --require-hashes -r requirements/build.txt \
 && pip install --no-cache-dir --require-hashes -r requirements/runtime.txt
COPY pyproject.toml README.md ./
COPY planner planner
COPY gcs gcs
COPY sim_bridge sim_bridge
COPY configs configs
RUN pip install --no-cache-dir --no-deps --no-build-isolation . \
 && mkdir -p /var/lib/persense && chown persense /var/lib/persense
USER persense
WORKDIR /var/lib/persense
ENTRYPOINT ["python", "-m", "gcs.cli"]
CMD ["gcs", "--config", "/opt/persense/configs/gcs.yaml"]
