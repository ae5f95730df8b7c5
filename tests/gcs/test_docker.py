"""docker/: the compose file runs the programs with the command lines the tests run."""

from __future__ import annotations

from pathlib import Path

import yaml

from gcs.closed_loop_run import ClosedLoopSpec, gcs_command, sim_command
from gcs.settings import load_settings

ROOT = Path(__file__).resolve().parents[2]


def test_compose_commands_are_the_closed_loop_commands() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text(encoding="utf-8"))
    services = compose["services"]
    assert set(services) == {"mosquitto", "gcs", "sim"}
    config = "/opt/persense/configs/docker.yaml"
    spec = ClosedLoopSpec(seed=1, duration=300.0, config=config, lockstep=False, speed=1.0)
    broker = ("--mqtt", "mosquitto:1883")
    assert services["gcs"]["command"] == [
        *gcs_command(spec, mavlink="udpin:0.0.0.0:14550", tlog="/var/lib/persense/gcs.tlog",
                     program=()), *broker]
    assert services["sim"]["command"] == [
        *sim_command(spec, mavlink="udpout:gcs:14550", truth_log="/var/lib/persense/truth.csv",
                     program=()), *broker]
    assert "mosquitto" in services["gcs"]["depends_on"]


def test_dockerfile_runs_as_a_non_root_user() -> None:
    lines = (ROOT / "docker" / "Dockerfile").read_text(encoding="utf-8").splitlines()
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")


def test_the_compose_configuration_parses_and_routes_detections_over_mqtt() -> None:
    from gcs.gcs_config import gcs_settings

    gcs = gcs_settings(load_settings(ROOT / "configs" / "docker.yaml"))
    assert gcs.detection_sources == ("mqtt",) and gcs.mqtt.host == "mosquitto"
    sim = load_settings(ROOT / "configs" / "docker.yaml").section("sim")
    assert sim["mqtt"]["topic"].format(target_id=1) == f"{gcs.mqtt.prefix}/detections/1"


def test_the_image_installs_from_the_locks_make_demo_installs() -> None:
    runs = [line for line in (ROOT / "docker" / "Dockerfile").read_text(
        encoding="utf-8").replace("\\\n", " ").splitlines() if line.startswith("RUN ")]
    installs = " ".join(runs)
    for lock in ("requirements/build.txt", "requirements/runtime.txt"):
        assert f"--require-hashes -r {lock}" in installs
    assert "--no-deps --no-build-isolation ." in installs
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    assert "$(PIP) install --require-hashes -r $(LOCKS)/runtime.txt" in makefile
    assert "--no-deps --no-build-isolation --editable ." in makefile
