"""MQTT security with a real mosquitto: TLS, passwords, and ACLs on the daemon's topics.

The broker listens with TLS only (a CA and certificates made for the test), refuses
anonymous clients and holds an ACL: the daemon reads detections and commands and writes
status; the vision pipeline writes detections only; operators write commands and read status.
The daemon runs as its own process; what it received is read from its status file.
"""

from __future__ import annotations

import asyncio
import json
import os
import ssl
import sys
from collections.abc import Callable
from pathlib import Path

import aiomqtt
import pytest

from gcs.commands.keys import ACL as SHIPPED_ACL
from tests.conftest import PAHO_REFUSED_TLS, Broker, TlsFiles, secured_broker
from tests.gcs.waiting import status_file_until, stop_processes

WAIT_S = 20.0
USERS = {"persense-gcs": "gcs-secret", "vision": "vision-secret", "operator": "op-secret"}
ACL = SHIPPED_ACL  # the tests hold the ACL that `persense keys` ships


def _detection(i: int) -> str:
    return json.dumps({"target_id": 1, "time_unix_us": 1_700_000_000_000_000 + i,
                       "lat": 40.7, "lon": -74.0, "source": {"sysid": 1}})


def _client(b: Broker, tls: TlsFiles | None, user: str | None = None,
            password: str | None = None) -> aiomqtt.Client:
    params = aiomqtt.TLSParameters(ca_certs=str(tls.ca)) if tls is not None else None
    return aiomqtt.Client(hostname=b.host, port=b.port, username=user,
                          password=password if password is not None else USERS.get(user or ""),
                          tls_params=params, timeout=5.0)


async def _refused(client: aiomqtt.Client) -> str:
    with pytest.raises(aiomqtt.MqttError) as info:
        async with client:
            pass
    return str(info.value)


@PAHO_REFUSED_TLS
def test_tls_passwords_and_acls_keep_out_who_does_not_belong(
        tmp_path: Path, broker: Callable[..., Broker]) -> None:
    b, tls, secret = secured_broker(broker, tmp_path, passwords=USERS, acl=ACL,
                                    user="persense-gcs")
    config = tmp_path / "gcs.yaml"
    config.write_text(
        "gcs:\n  detection_sources: [mqtt]\n  mqtt:\n"
        f"    host: {b.host}\n    port: {b.port}\n    username: persense-gcs\n"
        f"    password_file: {secret}\n    tls_ca: {tls.ca}\n", encoding="utf-8")
    status = tmp_path / "status.json"

    async def main() -> None:
        with (tmp_path / "gcs.log").open("wb") as log:
            daemon = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "gcs.cli", "gcs", "--config", str(config),
                "--mavlink", "udpin:127.0.0.1:0", "--tlog", str(tmp_path / "g.tlog"),
                "--status-file", str(status), stderr=log,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            await status_file_until(status, lambda d: d["counters"]["mqtt_connects"] >= 1)
            # No credentials, a wrong password, or no TLS: the broker does not let them in.
            await _refused(_client(b, tls))
            await _refused(_client(b, tls, "vision", "guess"))
            await _refused(_client(b, None, "vision"))
            # A certificate the CA did not sign is not trusted by the clients either.
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client(hostname=b.host, port=b.port, username="vision",
                                          password=USERS["vision"], timeout=5.0,
                                          tls_context=ssl.create_default_context()):
                    pass
            # The detection writer's detections arrive (and, with no vehicle heard yet, are
            # refused by the daemon for want of a clock); its commands never do.
            async with _client(b, tls, "vision") as vision:
                for i in range(5):
                    await vision.publish("persense/detections/1", _detection(i), qos=1)
                for _ in range(3):
                    await vision.publish("persense/cmd", json.dumps({"cmd": "pause"}), qos=1)
            async with _client(b, tls, "operator") as operator:
                await operator.publish("persense/detections/1", _detection(9), qos=1)
                await operator.publish("persense/cmd", json.dumps({"cmd": "level",
                                                                   "level": "road"}), qos=1)
            doc = await status_file_until(status, lambda d: d["level"] == "road")
            counters = doc["counters"]
            assert counters["mqtt_rejected"] == {"no_clock": 5}  # the operator's is not there
            assert counters["detections_mqtt"] == 0
            assert counters["operator_commands"] == 1 and not doc["paused"]
        finally:
            await stop_processes(daemon)
        assert daemon.returncode == 0

    asyncio.run(main())
