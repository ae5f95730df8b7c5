"""docker/: the compose file runs the programs with the command lines the tests run."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from gcs.settings import load_settings
from sim_bridge.closed_loop_run import ClosedLoopSpec, gcs_command, sim_command

ROOT = Path(__file__).resolve().parents[2]


def test_compose_commands_are_the_closed_loop_commands() -> None:
    services = _compose()["services"]
    assert set(services) == {"mosquitto", "gcs", "sim"}
    config = "/opt/persense/configs/docker.yaml"
    spec = ClosedLoopSpec(seed=1, duration=300.0, config=config, lockstep=False, speed=1.0)
    broker = ("--mqtt", "mosquitto:1883")
    assert services["gcs"]["command"] == [
        *gcs_command(spec, mavlink="udpin:0.0.0.0:14551", tlog="/var/lib/persense/gcs.tlog",
                     status="/var/lib/persense/status.json", program=(), evaluation=False),
        *broker, "--http", "0.0.0.0:8080"]
    # The simulator's second link is the observers' (QGroundControl, MAVProxy on the host).
    assert services["sim"]["command"] == [
        *sim_command(spec, mavlink="udpout:gcs:14551", truth_log="/var/lib/persense/truth.csv",
                     program=()), "--mavlink", "udpin:0.0.0.0:14560", *broker]
    assert "mosquitto" in services["gcs"]["depends_on"]


def _compose() -> dict[str, Any]:
    return dict(yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text(encoding="utf-8")))


def test_compose_publishes_mqtt_and_the_observer_link_on_the_host_s_loopback() -> None:
    services = _compose()["services"]
    assert services["mosquitto"]["ports"] == ["127.0.0.1:1883:1883"]
    assert services["sim"]["ports"] == ["127.0.0.1:14560:14560/udp"]
    assert "udpin:0.0.0.0:14560" in services["sim"]["command"]
    # The daemon's MAVLink input stays inside; its console is on the host's loopback, with
    # the token file compose mounts as a secret (a console bound to 0.0.0.0 needs one).
    assert services["gcs"]["ports"] == ["127.0.0.1:8080:8080"]
    assert services["gcs"]["secrets"] == ["console_token"]
    assert _compose()["secrets"]["console_token"] == {"file": "./console.token"}


def test_compose_keeps_the_recordings_in_a_volume() -> None:
    compose = _compose()
    assert "persense-data" in compose["volumes"]
    for name, path in (("gcs", "/var/lib/persense/gcs.tlog"),
                       ("sim", "/var/lib/persense/truth.csv")):
        service = compose["services"][name]
        assert service["volumes"] == ["persense-data:/var/lib/persense"]
        assert path in service["command"]


def test_compose_waits_for_healthy_services_in_order() -> None:
    services = _compose()["services"]
    for name in ("mosquitto", "gcs", "sim"):
        assert services[name]["healthcheck"]["test"][0] == "CMD", name
    assert services["gcs"]["depends_on"] == {"mosquitto": {"condition": "service_healthy"}}
    assert services["sim"]["depends_on"]["gcs"] == {"condition": "service_healthy"}


def _healthcheck(service: str, tmp_path: Path) -> list[str]:
    """The service's healthcheck command, run here: its python replaced by this one and the
    container's data folder by ``tmp_path``."""
    test = _compose()["services"][service]["healthcheck"]["test"]
    assert test[1:3] == ["python", "-c"]
    return [sys.executable, "-c", test[3].replace("/var/lib/persense", str(tmp_path))]


def _healthy(argv: list[str]) -> bool:
    return subprocess.run(argv, capture_output=True, timeout=30, check=False).returncode == 0


def test_the_daemon_s_healthcheck_follows_its_status_file(tmp_path: Path) -> None:
    check = _healthcheck("gcs", tmp_path)
    assert not _healthy(check)  # no status file yet
    status = tmp_path / "status.json"
    status.write_text(json.dumps({"time_unix": time.time()}), encoding="utf-8")
    assert _healthy(check)
    status.write_text(json.dumps({"time_unix": time.time() - 60}), encoding="utf-8")
    assert not _healthy(check)  # a daemon that stopped writing it


def test_the_simulator_s_healthcheck_follows_its_truth_log(tmp_path: Path) -> None:
    check = _healthcheck("sim", tmp_path)
    assert not _healthy(check)
    truth = tmp_path / "truth.csv"
    truth.write_text("t\n", encoding="utf-8")
    assert _healthy(check)
    stale = time.time() - 60
    os.utime(truth, (stale, stale))
    assert not _healthy(check)


def test_the_build_context_leaves_out_the_checkout_s_bulk() -> None:
    ignored = (ROOT / ".dockerignore").read_text(encoding="utf-8").split()
    for pattern in (".git", ".venv", ".venv-latest", "runs"):
        assert pattern in ignored
    copied = [line.split()[1] for line in (ROOT / "docker" / "Dockerfile").read_text(
        encoding="utf-8").splitlines() if line.startswith("COPY ")]
    assert not set(copied) & set(ignored)  # everything the image copies is sent


def test_dockerfile_runs_as_a_non_root_user() -> None:
    lines = (ROOT / "docker" / "Dockerfile").read_text(encoding="utf-8").splitlines()
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")


def test_the_compose_configuration_parses_and_routes_detections_over_mqtt() -> None:
    from gcs.gcs_config import gcs_settings

    gcs = gcs_settings(load_settings(ROOT / "configs" / "docker.yaml"))
    assert gcs.detection_sources == ("mqtt",) and gcs.mqtt.host == "mosquitto"
    assert gcs.http.token_file == "/run/secrets/console_token"
    # The compose command's --http on the container's address passes the daemon's check.
    assert dataclasses.replace(gcs, http=dataclasses.replace(
        gcs.http, bind="0.0.0.0:8080")).http.address() == ("0.0.0.0", 8080)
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
