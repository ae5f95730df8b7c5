"""Hostile input: MQTT payloads, MAVLink messages past the codec, configuration and map files.

Known-answer tests name each reject reason; hypothesis properties check that nothing crashes
the parsers and that what is accepted is finite and inside the operating area. The fast
variants run a few hundred examples each; the ``slow`` ones (PERSENSE_SLOW=1) run 10,000.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs.gcs_config import gcs_settings
from gcs.inputs import REJECT_REASONS, InputRejected, parse_operator_command
from gcs.mavlink import MavlinkCodec, MessageReceived, dialect
from gcs.safety import Geofence
from gcs.settings import load_settings, read_map_file
from gcs.station import GroundStation, OperatorCommandError, detection_from_json
from gcs.vehicles import CameraReport, CueReceived, Fleet
from planner.errors import ConfigError, MapError
from planner.geodesy import GeodeticOrigin

M = dialect
SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"
DETECTION_SCHEMA = json.loads((SCHEMAS / "detection.schema.json").read_text())
ORIGIN = GeodeticOrigin(lat_deg=40.7, lon_deg=-74.0, alt_m=10.0)
FENCE = Geofence(np.array([[-2000.0, -2000.0], [2000.0, -2000.0], [2000.0, 2000.0],
                           [-2000.0, 2000.0]]))
BOOT_US = 1_700_000_000_000_000
FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
needs_slow = pytest.mark.skipif(os.environ.get("PERSENSE_SLOW") != "1",
                                reason="set PERSENSE_SLOW=1 for 10k-example fuzzing")


def _fleet(clock_s: float = 100.0) -> Fleet:
    """One vehicle (sysid 1) that has reported SYSTEM_TIME and a position at ``clock_s``."""
    fleet = Fleet(ORIGIN)
    codec = MavlinkCodec(system_id=1, component_id=1)
    rx = MavlinkCodec()
    ms = round(clock_s * 1000)
    for msg in (M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 4, 3),
                M.MAVLink_system_time_message(BOOT_US + ms * 1000, ms),
                M.MAVLink_global_position_int_message(ms, 407_000_000, -740_000_000, 0, 100_000,
                                                      0, 0, 0, 0),
                M.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
        rx.receive_datagram(codec.encode(msg, now_us=BOOT_US), now_us=BOOT_US)
    for event in rx.events_received():
        assert isinstance(event, MessageReceived)
        fleet.receive(event.msg, now=0.0)
    return fleet


def _doc(**over: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {"target_id": 1, "time_unix_us": BOOT_US + 99_500_000, "lat": 40.701,
                           "lon": -74.001, "velocity": {"north": 1.0, "east": 2.0},
                           "h_acc": 3.0, "source": {"sysid": 1, "compid": 1}}
    doc.update(over)
    return {k: v for k, v in doc.items() if v is not None}


def _reason(payload: bytes | str, fleet: Fleet | None = None) -> str:
    with pytest.raises(InputRejected) as info:
        detection_from_json(payload, fleet or _fleet(), max_age=5.0, max_future=2.0,
                            fence=FENCE, max_bytes=4096)
    return info.value.reason


# -- detections: known answers ------------------------------------------------------------


def test_a_valid_detection_lands_in_the_map_frame_on_the_vehicles_clock() -> None:
    det = detection_from_json(json.dumps(_doc()), _fleet(), max_age=5.0, fence=FENCE)
    assert det.t == pytest.approx(99.5)
    x, y, _ = ORIGIN.to_enu(40.701, -74.001, ORIGIN.alt_m)
    assert det.x == pytest.approx(float(x), abs=0.02)
    assert det.y == pytest.approx(float(y), abs=0.02)
    assert (det.vx, det.vy, det.sigma, det.source) == (2.0, 1.0, 3.0, 1)
    jsonschema.validate(_doc(), DETECTION_SCHEMA)


@pytest.mark.parametrize(("payload", "reason"), [
    (b"x" * 5000, "too_large"),
    (b"\xff\xfe{", "not_json"),
    (b"{\"lat\": ", "not_json"),
    (b"[1, 2]", "schema"),
    (json.dumps(_doc(lat=None)), "schema"),
    (json.dumps(_doc(lat="40.7")), "schema"),
    (json.dumps(_doc(extra=1)), "schema"),
    (json.dumps(_doc(source={"sysid": 0})), "schema"),
    (json.dumps(_doc(source={"sysid": True})), "schema"),
    (json.dumps(_doc(velocity={"north": 1.0})), "schema"),
    (json.dumps(_doc(h_acc=-1.0)), "schema"),
    (json.dumps(_doc(time_unix_us=-5)), "schema"),
    ('{"target_id": 1, "time_unix_us": 1, "lat": NaN, "lon": 0, "source": {"sysid": 1}}',
     "not_finite"),
    (json.dumps(_doc(velocity={"north": math.inf, "east": 0.0})), "not_finite"),
    ('{"target_id": 1, "time_unix_us": 1, "lat": 1e999, "lon": 0, "source": {"sysid": 1}}',
     "not_finite"),
    (json.dumps(_doc(lat=91.0)), "out_of_range"),
    (json.dumps(_doc(lon=-180.5)), "out_of_range"),
    (json.dumps(_doc(lat=40.8)), "outside_area"),  # 11 km north
    (json.dumps(_doc(time_unix_us=BOOT_US + 90_000_000)), "stale"),
    (json.dumps(_doc(time_unix_us=BOOT_US + 110_000_000)), "future"),
])
def test_each_bad_detection_is_refused_with_its_reason(payload: bytes | str, reason: str) -> None:
    assert _reason(payload) == reason


def test_a_detection_with_an_unphysical_accuracy_or_velocity_is_refused() -> None:
    # h_acc² of 1e200 overflows the track estimator when the detection is fused.
    for doc in (_doc(h_acc=1e200), _doc(h_acc=100_001.0),
                _doc(velocity={"north": 1e200, "east": 0.0}),
                _doc(velocity={"north": 0.0, "east": -101.0})):
        assert _reason(json.dumps(doc)) == "out_of_range", doc
        assert not jsonschema.Draft202012Validator(DETECTION_SCHEMA).is_valid(doc)
    det = detection_from_json(json.dumps(_doc(h_acc=100_000.0)), _fleet(), max_age=5.0,
                              fence=FENCE)
    assert det.sigma == 100_000.0


def test_a_key_given_twice_is_refused_in_detections_and_commands() -> None:
    # json.loads keeps the last of two keys; a schema validator or another reader may not.
    doc = json.dumps(_doc())
    twice = doc.replace('"lat": 40.701', '"lat": 40.701, "lat": 40.702')
    assert twice != doc and _reason(twice) == "duplicate_key"
    nested = doc.replace('"sysid": 1', '"sysid": 1, "sysid": 2')
    assert nested != doc and _reason(nested) == "duplicate_key"
    for bad in ('{"cmd": "pause", "cmd": "resume"}',
                '{"cmd": "cue", "lat": 40.7, "lon": -74, "sigma": 4, "sigma": 4000}'):
        with pytest.raises(InputRejected) as info:
            parse_operator_command(bad)
        assert info.value.reason == "duplicate_key" and "given twice" in str(info.value), bad


def test_an_h_acc_below_the_physical_minimum_is_refused_naming_the_field() -> None:
    for h_acc in (1e-300, 0.0, 0.099):
        with pytest.raises(InputRejected, match="h_acc") as info:
            detection_from_json(json.dumps(_doc(h_acc=h_acc)), _fleet(), max_age=5.0,
                                fence=FENCE)
        assert info.value.reason == "out_of_range"
        assert not jsonschema.Draft202012Validator(DETECTION_SCHEMA).is_valid(_doc(h_acc=h_acc))
    det = detection_from_json(json.dumps(_doc(h_acc=0.1)), _fleet(), max_age=5.0,
                              fence=FENCE)
    assert det.sigma == 0.1  # gcs.inputs.MIN_H_ACC


def test_a_detection_of_another_target_is_refused() -> None:
    with pytest.raises(InputRejected) as info:
        detection_from_json(json.dumps(_doc(target_id=2)), _fleet(), max_age=5.0, fence=FENCE,
                            target_id=1)
    assert info.value.reason == "other_target"
    assert detection_from_json(json.dumps(_doc(target_id=1)), _fleet(), max_age=5.0,
                               fence=FENCE, target_id=1).source == 1


def test_without_a_vehicles_clock_a_detection_cannot_be_placed_in_time() -> None:
    assert _reason(json.dumps(_doc()), Fleet(ORIGIN)) == "no_clock"


def test_operator_commands_are_checked_against_their_schema() -> None:
    assert parse_operator_command('{"cmd": "level", "level": "road"}').value == "road"
    cue = parse_operator_command('{"cmd": "cue", "lat": 40.7, "lon": -74, "sigma": 4}')
    assert (cue.lat, cue.lon, cue.sigma) == (40.7, -74.0, 4.0)
    for bad in ('{"cmd": "level", "level": "everything"}', '{"cmd": "rm -rf"}',
                '{"cmd": "pause", "now": true}', '{"cmd": "cue", "lat": 95, "lon": 0}',
                '{"cmd": "cue", "lat": 1, "lon": 0, "sigma": 0}', '{"cmd": 1}', "null",
                '{"cmd": "cue", "lat": Infinity, "lon": 0}', "[" * 100_000):
        with pytest.raises(InputRejected):
            parse_operator_command(bad, max_bytes=200_000)


CMD_SCHEMA = json.loads((SCHEMAS / "cmd.schema.json").read_text())


def test_a_cue_with_an_unphysical_sigma_or_speed_is_refused() -> None:
    # sigma² of 1e200 overflows the track estimator's covariance.
    for bad, reason in (('{"cmd": "cue", "lat": 40.7, "lon": -74, "sigma": 1e200}', "out_of_range"),
                        ('{"cmd": "cue", "lat": 40.7, "lon": -74, "sigma": 1e308}', "out_of_range"),
                        ('{"cmd": "cue", "lat": 40.7, "lon": -74, "vn": 1e200}', "out_of_range"),
                        ('{"cmd": "cue", "lat": 40.7, "lon": -74, "ve": -101}', "out_of_range"),
                        ('{"cmd": "cue", "lat": 40.7, "lon": -74, "sigma": 1e400}', "not_finite")):
        with pytest.raises(InputRejected) as info:
            parse_operator_command(bad)
        assert info.value.reason == reason, bad
    # The daemon's bounds: the operating area's size and twice v_T,max.
    cue = '{"cmd": "cue", "lat": 40.7, "lon": -74, "vn": 30, "ve": 40, "sigma": 5000}'
    assert parse_operator_command(cue).sigma == 5000.0
    for kwargs in ({"max_sigma": 4000.0}, {"max_speed": 49.0}):
        with pytest.raises(InputRejected) as info:
            parse_operator_command(cue, **kwargs)  # type: ignore[arg-type]
        assert info.value.reason == "out_of_range"
    ok = parse_operator_command(cue, max_sigma=5000.0, max_speed=50.0)
    assert (ok.vn, ok.ve, ok.sigma) == (30.0, 40.0, 5000.0)


CMD_CASES = [
    ({"cmd": "pause"}, True), ({"cmd": "resume"}, True),
    ({"cmd": "pause", "vehicle": 1}, True), ({"cmd": "resume", "vehicle": 255}, True),
    ({"cmd": "resume", "vehicle": 0}, False), ({"cmd": "pause", "vehicle": 256}, False),
    ({"cmd": "resume", "vehicle": True}, False), ({"cmd": "resume", "vehicle": "1"}, False),
    ({"cmd": "pause", "vehicle": 1.5}, False),
    ({"cmd": "level", "level": "road"}, True), ({"cmd": "planner", "planner": "cooperative"}, True),
    ({"cmd": "cue", "lat": 40.7, "lon": -74.0}, True),
    ({"cmd": "cue", "lat": -90, "lon": 180, "vn": -100, "ve": 100, "sigma": 100_000}, True),
    ({"cmd": "planner", "planner": 5}, False), ({"cmd": "planner", "level": "x"}, False),
    ({"cmd": "planner", "planner": ""}, False), ({"cmd": "planner", "planner": "p" * 65}, False),
    ({"cmd": "pause", "now": True}, False), ({"cmd": "resume", "level": "road"}, False),
    ({"cmd": "level", "level": "everything"}, False), ({"cmd": "level"}, False),
    ({"cmd": "cue", "lat": 95, "lon": 0}, False), ({"cmd": "cue", "lat": 0, "lon": -181}, False),
    ({"cmd": "cue", "lat": 0}, False), ({"cmd": "cue", "lat": 0, "lon": 0, "sigma": 0}, False),
    ({"cmd": "cue", "lat": 0, "lon": 0, "sigma": 1e200}, False),
    ({"cmd": "cue", "lat": 0, "lon": 0, "vn": 1e200}, False),
    ({"cmd": "cue", "lat": 0, "lon": 0, "ve": "1"}, False),
    ({"cmd": "cue", "lat": 0, "lon": 0, "extra": 1}, False),
    ({"cmd": "rm -rf"}, False), ({"cmd": 1}, False), ({}, False), ([], False),
    ({"cmd": "pause", "id": "cli-1f3a.2:x_y"}, True),
    ({"cmd": "cue", "lat": 0, "lon": 0, "id": "i" * 64}, True),
    ({"cmd": "level", "level": "road", "id": "i" * 65}, False),
    ({"cmd": "resume", "id": ""}, False), ({"cmd": "resume", "id": 7}, False),
    ({"cmd": "planner", "planner": "cooperative", "id": "a b"}, False),
    ({"cmd": "pause", "id": "\u001b[2J"}, False),
]


@pytest.mark.parametrize(("doc", "valid"), CMD_CASES)
def test_the_cmd_schema_agrees_with_the_parser(doc: Any, valid: bool) -> None:
    assert jsonschema.Draft202012Validator(CMD_SCHEMA).is_valid(doc) is valid
    try:
        parse_operator_command(json.dumps(doc))
        accepted = True
    except InputRejected:
        accepted = False
    assert accepted is valid


# -- detections: properties -----------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.sampled_from([*_doc(), "x", "north", "east", "sysid", "compid"]),
                      children, max_size=6),
    max_leaves=20)


@st.composite
def mutated_detections(draw: st.DrawFn) -> bytes:
    """Valid documents with fields replaced, dropped or added, then maybe byte-mangled."""
    doc = _doc(time_unix_us=BOOT_US + draw(st.integers(80_000_000, 120_000_000)),
               lat=draw(st.floats(40.6, 40.8)), lon=draw(st.floats(-74.1, -73.9)))
    for key in draw(st.lists(st.sampled_from([*doc, "alt", "vel_acc", "time_boot_ms", "x"]),
                             max_size=3)):
        if draw(st.booleans()):
            doc.pop(key, None)
        else:
            doc[key] = draw(json_values)
    raw = bytearray(json.dumps(doc, allow_nan=True).encode())
    match draw(st.integers(0, 3)):
        case 0 if raw:
            del raw[draw(st.integers(0, len(raw) - 1)):]
        case 1 if raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << draw(st.integers(0, 7))
        case _:
            pass
    return bytes(raw)


def _check_detection_parser(payload: bytes) -> None:
    fleet = _fleet()
    try:
        det = detection_from_json(payload, fleet, max_age=5.0, max_future=2.0, fence=FENCE)
    except InputRejected as exc:
        assert exc.reason in REJECT_REASONS
        return
    # Accepted: the document is one the schema allows, and the detection is usable.
    jsonschema.validate(json.loads(payload), DETECTION_SCHEMA)
    values = [det.t, det.x, det.y, det.sigma, det.vx or 0.0, det.vy or 0.0]
    assert all(math.isfinite(v) for v in values) and det.sigma > 0
    assert math.isfinite(det.sigma**2)  # the track estimator's covariance
    assert FENCE.contains(np.array([[det.x, det.y]]))[0]
    assert 95.0 - 1e-6 <= det.t <= 102.0 + 1e-6


@FAST
@given(st.one_of(st.binary(max_size=300), mutated_detections(),
                 json_values.map(lambda v: json.dumps(v, allow_nan=True).encode())))
def test_the_detection_parser_refuses_or_accepts_any_bytes(payload: bytes) -> None:
    _check_detection_parser(payload)


@pytest.mark.slow
@needs_slow
@SLOW
@given(st.one_of(st.binary(max_size=300), mutated_detections(),
                 json_values.map(lambda v: json.dumps(v, allow_nan=True).encode())))
def test_the_detection_parser_refuses_or_accepts_any_bytes_10k(payload: bytes) -> None:
    _check_detection_parser(payload)


# -- the MAVLink receive path past the codec --------------------------------------------------

_FIELDS = {
    "GLOBAL_POSITION_INT": lambda d: M.MAVLink_global_position_int_message(
        d(st.integers(0, 2**32 - 1)), d(st.integers(-(2**31), 2**31 - 1)),
        d(st.integers(-(2**31), 2**31 - 1)), d(st.integers(-(2**31), 2**31 - 1)),
        d(st.integers(-(2**31), 2**31 - 1)), 0, 0, 0, d(st.integers(0, 65535))),
    "ATTITUDE": lambda d: M.MAVLink_attitude_message(
        d(st.integers(0, 2**32 - 1)), 0.0, 0.0, d(st.floats(width=32)), 0.0, 0.0, 0.0),
    "CAMERA_TRACKING_GEO_STATUS": lambda d: M.MAVLink_camera_tracking_geo_status_message(
        d(st.integers(0, 255)), d(st.integers(-(2**31), 2**31 - 1)),
        d(st.integers(-(2**31), 2**31 - 1)), d(st.floats(width=32)), d(st.floats(width=32)),
        d(st.floats(width=32)), d(st.floats(width=32)), d(st.floats(width=32)),
        d(st.floats(width=32)), d(st.floats(width=32)), d(st.floats(width=32)),
        d(st.floats(width=32)), d(st.floats(width=32)), 0),
    "FOLLOW_TARGET": lambda d: M.MAVLink_follow_target_message(
        d(st.integers(0, 2**64 - 1)), d(st.integers(0, 255)),
        d(st.integers(-(2**31), 2**31 - 1)), d(st.integers(-(2**31), 2**31 - 1)),
        d(st.floats(width=32)), [d(st.floats(width=32)) for _ in range(3)], [0.0] * 3,
        [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [d(st.floats(width=32)) for _ in range(3)], 0),
    "HEARTBEAT": lambda d: M.MAVLink_heartbeat_message(
        d(st.integers(0, 255)), d(st.integers(0, 255)), d(st.integers(0, 255)),
        d(st.integers(0, 2**32 - 1)), d(st.integers(0, 255)), 3),
    "VFR_HUD": lambda d: M.MAVLink_vfr_hud_message(d(st.floats(width=32)), 0.0, 0, 0, 0.0, 0.0),
    "SYSTEM_TIME": lambda d: M.MAVLink_system_time_message(d(st.integers(0, 2**64 - 1)),
                                                           d(st.integers(0, 2**32 - 1))),
}


@st.composite
def hostile_streams(draw: st.DrawFn) -> list[bytes]:
    """CRC-valid frames of the messages the daemon acts on, with any field values, from
    vehicle 1 or an unknown system; some then truncated or bit-flipped."""
    frames = []
    for _ in range(draw(st.integers(1, 12))):
        codec = MavlinkCodec(system_id=draw(st.sampled_from([1, 1, 1, 9])), component_id=1)
        msg = _FIELDS[draw(st.sampled_from(sorted(_FIELDS)))](draw)
        raw = bytearray(codec.encode(msg, now_us=BOOT_US))
        match draw(st.integers(0, 4)):
            case 0:
                del raw[draw(st.integers(0, len(raw) - 1)):]
            case 1:
                i = draw(st.integers(0, len(raw) - 1))
                raw[i] ^= 1 << draw(st.integers(0, 7))
            case _:
                pass
        frames.append(bytes(raw))
    return frames


def _check_receive_path(frames: list[bytes]) -> None:
    fleet = _fleet()
    rx = MavlinkCodec()
    for frame in frames:
        rx.receive_datagram(frame, now_us=BOOT_US)
    for event in rx.events_received():
        if not isinstance(event, MessageReceived):
            continue
        for fleet_event in fleet.receive(event.msg, now=1.0):
            match fleet_event:
                case CameraReport(detection=det) if det is not None:
                    assert all(math.isfinite(v) for v in (det.t, det.x, det.y, det.sigma))
                    assert det.sigma > 0
                case CueReceived(cue=cue):
                    assert all(math.isfinite(v) for v in (cue.x, cue.y, cue.vx, cue.vy,
                                                          cue.sigma))
    for v in fleet.vehicles.values():
        if v.has_state:
            assert all(math.isfinite(c) for c in (v.x, v.y, v.z, v.psi))


@FAST
@given(hostile_streams())
def test_any_message_the_daemon_acts_on_leaves_a_finite_fleet(frames: list[bytes]) -> None:
    _check_receive_path(frames)


@pytest.mark.slow
@needs_slow
@SLOW
@given(hostile_streams())
def test_any_message_the_daemon_acts_on_leaves_a_finite_fleet_10k(frames: list[bytes]) -> None:
    _check_receive_path(frames)


# -- configuration and map files --------------------------------------------------------------

CONFIG = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "gcs.yaml")
                        .read_text())


def _paths(tree: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    if isinstance(tree, dict):
        out = [prefix] if prefix else []
        for key, value in tree.items():
            out += _paths(value, (*prefix, str(key)))
        return out
    return [prefix]


CONFIG_PATHS = _paths(CONFIG)


@st.composite
def mutated_configs(draw: st.DrawFn) -> tuple[dict[str, Any], tuple[str, ...]]:
    doc = json.loads(json.dumps(CONFIG))
    path = draw(st.sampled_from(CONFIG_PATHS))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = draw(json_values)
    return doc, path


def _check_config(tmp: Path, doc: dict[str, Any], path: tuple[str, ...]) -> None:
    file = tmp / "fuzz.yaml"
    file.write_text(yaml.safe_dump(doc), encoding="utf-8")
    try:
        gcs_settings(load_settings(file))
    except ConfigError as exc:
        # The error names the file and a field (the one changed, or one it feeds).
        assert str(file) in str(exc) or str(file) in exc.field
        assert "." in exc.field or exc.field.startswith("gcs")


@FAST
@given(mutated_configs())
def test_a_mangled_config_fails_with_an_error_that_names_the_field(
        tmp_path_factory: pytest.TempPathFactory,
        case: tuple[dict[str, Any], tuple[str, ...]]) -> None:
    _check_config(tmp_path_factory.mktemp("cfg"), *case)


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    file = tmp_path / "bad.yaml"
    for text, field in (("gcs:\n  mqtt:\n    port: 70000\n", "gcs.mqtt.port"),
                        ("gcs:\n  detection_max_future: .nan\n", "gcs.detection_max_future"),
                        ("gcs:\n  signing:\n    link_id: 300\n", "gcs.signing.link_id"),
                        ("gcs:\n  mqtt:\n    tls_cert: c.pem\n", "gcs.mqtt.tls_cert"),
                        ("gcs:\n  signing:\n    key: abc\n", "gcs.signing.key")):
        file.write_text(text)
        with pytest.raises(ConfigError) as info:
            gcs_settings(load_settings(file))
        assert info.value.field.endswith(field), (text, info.value)


@st.composite
def mangled_maps(draw: st.DrawFn) -> bytes:
    from gcs.settings import load_map
    from planner.mapformat import map_to_json

    text = bytearray(map_to_json(load_map(load_settings(None).map)).encode())
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(text) - 1))
        match draw(st.integers(0, 2)):
            case 0:
                text[i] ^= 1 << draw(st.integers(0, 7))
            case 1:
                del text[i:]
            case _:
                text[i:i + 1] = draw(st.sampled_from([b"-", b"1e999", b"NaN", b"[]", b"{}",
                                                      b"\"x\"", b"null"]))
        if not text:
            break
    return bytes(text)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mangled_maps())
def test_a_mangled_map_file_fails_with_an_error_that_names_the_file(
        tmp_path_factory: pytest.TempPathFactory, text: bytes) -> None:
    file = tmp_path_factory.mktemp("map") / "city.json"
    file.write_bytes(text)
    try:
        read_map_file(file)
    except MapError as exc:
        assert str(file) in str(exc)


def test_a_cue_on_the_operating_area_boundary_is_refused() -> None:
    import dataclasses

    from gcs.gcs_config import GeofenceSettings
    from gcs.resolution import position_from_wire
    from gcs.settings import load_map

    settings = load_settings(None)
    city = load_map(settings.map)
    lat, lon, _ = city.origin.to_geodetic(300.0, 400.0, 0.0)
    x, y, _ = position_from_wire(city.origin, round(lat * 1e7), round(lon * 1e7), 0)
    # The cue's own position (after the degE7 wire rounding) lies on the area's west edge,
    # which the even-odd count alone counted in.
    polygon = ((x, y - 1000.0), (x + 3000.0, y - 1000.0), (x + 3000.0, y + 1000.0),
               (x, y + 1000.0))
    gcs = dataclasses.replace(gcs_settings(settings), geofence=GeofenceSettings(
        polygon=polygon, margin=0.0))
    station = GroundStation(city, settings.planner, gcs)
    with pytest.raises(OperatorCommandError, match="outside the operating area"):
        station.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": lon}))
    assert not station.session.tracker.initialised
    _, inside, _ = city.origin.to_geodetic(x + 5.0, y, 0.0)  # 5 m east: inside
    station.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": inside}))
    assert station.session.tracker.initialised
