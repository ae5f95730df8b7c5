"""The simulator's MQTT detections with a real mosquitto: credentials and TLS, a broker that
restarts, a queue that overflows, and the configuration errors of ``sim.mqtt``."""

from __future__ import annotations

import asyncio
import json
import os
import random
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiomqtt
import jsonschema
import pytest

from gcs.backoff import Backoff
from gcs.cli import main
from gcs.mqtt_client import MqttSession
from planner.errors import ConfigError
from sim_bridge.commands.sim import SimMqttSection, check_topic
from sim_bridge.sim_shell import DetectionPublisher
from tests.conftest import PAHO_REFUSED_TLS, Broker, secured_broker

WAIT_S = 20.0
SCHEMA = Path(__file__).resolve().parents[2] / "docs" / "schemas" / "detection.schema.json"
USERS = {"vision": "vision-secret", "reader": "reader-secret"}
ACL = """\
user vision
topic write persense/detections/#

user reader
topic read persense/detections/#
"""


def _session(host: str, port: int, **options: Any) -> MqttSession:
    """A broker session that reconnects fast (0.05 s, capped at 0.2 s)."""
    return MqttSession(host=host, port=port, options=options,
                       backoff=Backoff(initial_s=0.05, max_s=0.2), rng=random.Random(0))


async def _collect(client: aiomqtt.Client, n: int, last: str | None = None) -> list[bytes]:
    """The first ``n`` payloads the subscribed ``client`` receives, or those up to ``last``."""
    got: list[bytes] = []
    async with asyncio.timeout(WAIT_S):
        async for message in client.messages:
            assert isinstance(message.payload, bytes | bytearray)
            got.append(bytes(message.payload))
            if len(got) >= n or (last is not None and got[-1] == last.encode()):
                return got
    raise AssertionError("unreachable")


@PAHO_REFUSED_TLS
def test_persense_sim_publishes_with_a_password_over_tls(
        tmp_path: Path, broker: Callable[..., Broker]) -> None:
    b, tls, secret = secured_broker(broker, tmp_path, passwords=USERS, acl=ACL, user="vision")
    log = tmp_path / "sim.log"

    async def main_() -> None:
        reader = aiomqtt.Client(hostname=b.host, port=b.port, username="reader",
                                password=USERS["reader"], timeout=5.0,
                                tls_params=aiomqtt.TLSParameters(ca_certs=str(tls.ca)))
        async with reader:
            await reader.subscribe("persense/detections/+", qos=1)
            collecting = asyncio.create_task(_collect(reader, 5))
            with log.open("wb") as err:
                sim = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "gcs.cli", "sim", "--uavs", "2", "--seed", "1",
                    "--duration", "120", "--speed", "40", "--cue",
                    "--mavlink", "udpout:127.0.0.1:9",  # nobody listens: MQTT only
                    "--mqtt", f"{b.host}:{b.port}", "--mqtt-username", "vision",
                    "--mqtt-password-file", str(secret), "--mqtt-tls-ca", str(tls.ca),
                    stderr=err, env={**os.environ, "PYTHONUNBUFFERED": "1"})
            try:
                docs = await collecting
                async with asyncio.timeout(WAIT_S):
                    assert await sim.wait() == 0
            finally:
                if sim.returncode is None:
                    sim.kill()
                    await sim.wait()
        schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
        for raw in docs:
            doc = json.loads(raw)
            jsonschema.validate(doc, schema)
            assert doc["target_id"] == 1

    asyncio.run(main_())
    text = log.read_text()
    assert "(TLS): connected" in text
    assert " dropped; 1 connections, 0 failed" in text and " 0 dropped" in text


def test_a_restarted_broker_gets_what_was_queued_while_it_was_down(
        broker: Callable[..., Broker]) -> None:
    b = broker()

    async def main_() -> None:
        pub = DetectionPublisher(_session(b.host, b.port), label="test", qos=1)
        running = asyncio.create_task(pub.run())
        async with aiomqtt.Client(hostname=b.host, port=b.port) as sub:
            await sub.subscribe("t/+", qos=1)
            collecting = asyncio.create_task(_collect(sub, 3))
            for i in range(3):
                pub.put("t/1", f"before {i}")
            assert [p.decode() for p in await collecting] == [f"before {i}" for i in range(3)]
        b.stop()
        async with asyncio.timeout(WAIT_S):
            while pub.connected:
                await asyncio.sleep(0.02)
        for i in range(4):
            pub.put("t/1", f"while down {i}")
        async with asyncio.timeout(WAIT_S):  # reconnects fail meanwhile
            while pub.stats.failures < 2:
                await asyncio.sleep(0.02)
        assert pub.pending == 4
        b.start()  # the same port and configuration
        async with aiomqtt.Client(hostname=b.host, port=b.port) as sub:
            await sub.subscribe("t/+", qos=1)
            collecting = asyncio.create_task(_collect(sub, 9, last="after 4"))
            for i in range(5):
                pub.put("t/1", f"after {i}")
            got = [p.decode() for p in await collecting]
        # The subscriber may have come after the publisher delivered some of the queue; what
        # it got is in order: the end of the queue, then every later message.
        down = [f"while down {i}" for i in range(4)]
        assert got[-5:] == [f"after {i}" for i in range(5)]
        assert got[:-5] == down[len(down) - len(got[:-5]):]
        pub.close()
        async with asyncio.timeout(WAIT_S):
            await running
        assert pub.stats.connects == 2 and pub.stats.published == 12
        assert pub.stats.dropped == 0

    asyncio.run(main_())


def test_a_full_queue_drops_its_oldest_and_counts_them() -> None:
    # Port 9 (discard) on loopback: nothing listens, every connection is refused.
    pub = DetectionPublisher(_session("127.0.0.1", 9, timeout=1.0), label="nobody", queue=3)

    async def main_() -> None:
        running = asyncio.create_task(pub.run())
        for i in range(5):
            pub.put("t/1", str(i))
        assert pub.pending == 3 and pub.stats.dropped == 2
        async with asyncio.timeout(WAIT_S):
            while pub.stats.failures < 2:
                await asyncio.sleep(0.02)
        pub.close()
        async with asyncio.timeout(WAIT_S):
            await running

    asyncio.run(main_())
    # What could never be delivered is counted too.
    assert pub.stats.dropped == 5 and pub.stats.published == 0 and pub.stats.connects == 0


@pytest.mark.parametrize(("fields", "field", "reason"), [
    ({"topic": "persense/detections/#"}, "sim.mqtt.topic", "cannot hold"),
    ({"topic": "persense/{uav}"}, "sim.mqtt.topic", "only {target_id}"),
    ({"topic": ""}, "sim.mqtt.topic", "must not be empty"),
    ({"qos": 3}, "sim.mqtt.qos", "0, 1 or 2"),
    ({"queue": 0}, "sim.mqtt.queue", ">= 1"),
    ({"port": 0}, "sim.mqtt.port", "1..65535"),
    ({"password_file": "p"}, "sim.mqtt.password_file", "needs sim.mqtt.username"),
    ({"tls_ca": "ca", "tls_cert": "c"}, "sim.mqtt.tls_cert", "go together"),
    ({"tls_cert": "c", "tls_key": "k"}, "sim.mqtt.tls_ca", "needs tls_ca"),
    ({"reconnect_initial": 5.0, "reconnect_max": 1.0}, "sim.mqtt.reconnect_initial", "<="),
])
def test_sim_mqtt_errors_name_the_field(fields: dict[str, object], field: str,
                                        reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        SimMqttSection(**fields)  # type: ignore[arg-type]
    assert info.value.field == field and reason in str(info.value)


def test_topic_substitutes_the_target_id() -> None:
    assert check_topic("persense/detections/{target_id}") == "persense/detections/1"
    assert check_topic("fixed/topic") == "fixed/topic"


def test_the_command_line_refuses_bad_broker_options_before_flying(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["sim", "--duration", "1", "--mavlink", "udpout:127.0.0.1:9", "--mqtt",
            "127.0.0.1:9"]
    assert main([*base, "--mqtt-topic", "a/+/b"]) == 2
    assert "sim.mqtt.topic" in capsys.readouterr().err
    assert main([*base, "--mqtt-username", "u", "--mqtt-password-file",
                 str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "sim.mqtt.password_file" in err and "cannot read" in err
    assert main([*base, "--mqtt-tls-ca", str(tmp_path / "no-ca.pem")]) == 2
    err = capsys.readouterr().err
    assert "sim.mqtt.tls_ca" in err and "not a readable file" in err
    config = tmp_path / "old.yaml"
    config.write_text("sim:\n  mqtt_topic: persense/detections\n", encoding="utf-8")
    assert main(["sim", "--config", str(config)]) == 2
    assert "sim.mqtt_topic" in capsys.readouterr().err
