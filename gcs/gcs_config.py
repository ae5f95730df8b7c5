"""The ``gcs:`` configuration section of ``persense gcs``, parsed and validated once.

See docs/gcs.md for every field. The map, planner (ΔT, altitudes, R_min, sensor σ) and
vehicle sections are the shared ones of :mod:`gcs.settings`: the daemon plans on the map the
simulator flies in.
"""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from planner.citymap import CityMap
from planner.config import PlannerConfig, dataclass_from_mapping
from planner.errors import ConfigError

from .mavlink import parse_link_url
from .mavlink.urls import LinkUrl, SerialUrl, TcpInUrl, UdpInUrl
from .mqtt_client import BrokerAccount, check_topic_level
from .safety import Geofence
from .settings import Settings

__all__ = [
    "MAX_FENCE_VERTICES",
    "ROAD_LEVELS",
    "GcsSettings",
    "GeofenceSettings",
    "HttpSettings",
    "MqttSettings",
    "SigningSettings",
    "StreamRequest",
    "check_level_on_map",
    "check_planner_level",
    "envelope_for",
    "gcs_settings",
    "geofence_for",
    "unprotected_inputs",
    "vehicle_altitude",
]


@dataclass(frozen=True, kw_only=True)
class StreamRequest:
    """Telemetry rates requested with MAV_CMD_SET_MESSAGE_INTERVAL, Hz (0: leave as is)."""

    GLOBAL_POSITION_INT: float = 4.0
    ATTITUDE: float = 10.0
    VFR_HUD: float = 2.0
    SYSTEM_TIME: float = 1.0
    HEARTBEAT: float = 1.0
    EXTENDED_SYS_STATE: float = 1.0  # landed_state: a vehicle on the ground leaves planning


@dataclass(frozen=True, kw_only=True)
class MqttSettings(BrokerAccount):
    """The broker (``host: null`` disables MQTT) and the topic layout under ``prefix``.

    Topics: ``{prefix}/detections/{target}`` (in), ``{prefix}/cmd`` (in, never retained),
    ``{prefix}/status`` (out, retained, ``status_hz``). The account's fields (username,
    password file, TLS) are :class:`gcs.mqtt_client.BrokerAccount`'s.
    """

    host: str | None = None
    port: int = 1883
    prefix: str = "persense"
    target: str = "+"
    status_hz: float = 1.0
    max_payload: int = 4096
    reconnect_initial: float = 0.5
    reconnect_max: float = 10.0


@dataclass(frozen=True, kw_only=True)
class SigningSettings:
    """MAVLink 2 signing of every link (docs/security.md).

    Attributes:
        key_file: a file whose first line is the passphrase; the key is its SHA-256 (as
            MAVProxy's ``signing setup`` and ``persense sim --signing-key``). None: unsigned.
        accept_unsigned: also act on unsigned packets (wrongly signed and replayed ones are
            refused regardless). Off by default: with a key, only signed packets count.
        unsigned_message_ids: message ids accepted unsigned anyway (RADIO_STATUS = 109 for
            SiK radios, which inject it unsigned).
        link_id: the link id written into our signatures.
    """

    key_file: str | None = None
    accept_unsigned: bool = False
    unsigned_message_ids: tuple[int, ...] = ()
    link_id: int = 0


@dataclass(frozen=True, kw_only=True)
class HttpSettings:
    """The operator's console (docs/gcs.md, "The operator's console"; docs/security.md).

    Attributes:
        bind: ``HOST:PORT`` to serve the console on (a bare ``PORT`` is 127.0.0.1's; port 0:
            one the system picks, written to ``--ready-file``); None: no console.
        token_file: a file whose first line is the token the page and every API request
            must present (16 or more of ``A-Z a-z 0-9 . _ ~ -``); None: a random token made
            at start and logged once in the console's URL. Required to bind an address other
            than loopback.
        push_hz: how often the page is sent the state, Hz (5..60).
    """

    bind: str | None = None
    token_file: str | None = None
    push_hz: float = 10.0

    def address(self) -> tuple[str, int] | None:
        """``bind`` as (host, port), or None without a console.

        Raises:
            ConfigError: ``bind`` is not ``HOST:PORT`` (or ``PORT``) with a port 0..65535.
        """
        if self.bind is None:
            return None
        host, sep, port = self.bind.rpartition(":")
        if not port.isdigit() or not 0 <= int(port) <= 65535 or (sep and not host):
            raise ConfigError("gcs.http.bind", f"{self.bind!r} is not HOST:PORT (or PORT) "
                                               f"with a port in 0..65535")
        return host.strip("[]") if sep else "127.0.0.1", int(port)


@dataclass(frozen=True, kw_only=True)
class GeofenceSettings:
    """The operating area: ``polygon`` [[x, y], ...] in the map frame (m), or, when null,
    the map's extent grown by ``margin`` m; the minimum altitude above home, m; and the
    minimum separation between UAVs, m, kept by giving each its own altitude at least that
    far from every other's (checked at start-up); ``building_clearance``: how far above the
    map's tallest building every UAV's altitude must be, m (checked at start-up: the UAVs fly
    level over the whole town); ``buffer``: how far inside the boundary a planned path must
    stay, m (None: 2·``planner.uav.r_min``, room for the turn back)."""

    polygon: tuple[tuple[float, ...], ...] | None = None
    margin: float = 1000.0
    min_altitude: float = 60.0
    min_separation: float = 10.0
    building_clearance: float = 10.0
    buffer: float | None = None


@dataclass(frozen=True, kw_only=True)
class GcsSettings:
    """The ``gcs:`` section.

    Attributes:
        mavlink: link URLs (``udpin:0.0.0.0:14550``, ``udpout:H:P``, ``tcp:H:P``, serial).
        forward: link URLs of other ground stations (QGroundControl, MAVProxy) that get
            every vehicle frame, and whose frames go on to the vehicles by MAVLink routing
            (docs/gcs.md, "Watching alongside the daemon"); none by default.
        forward_rate: frames per second each forward link may send on to the vehicles
            (a burst of one second's worth); beyond that they are dropped and counted, so
            that a flooding peer cannot fill the vehicles' uplink.
        profile: ``auto`` (from HEARTBEAT.autopilot), ``ardupilot``, ``px4`` or ``position``.
        vehicles: system ids expected; the i-th flies at ``planner.uav.altitudes[i]``.
            Unlisted vehicles are taken in as heard, after the listed ones.
        link_timeout: silence that takes a vehicle out of planning, s (shell clock).
        heartbeat_hz: the GCS HEARTBEAT rate.
        streams: rates requested from each vehicle.
        step_grace: once the vehicles' clock reaches a step, how long (shell clock, s) to
            wait for every vehicle's report of that step before planning without it.
        wait_for_camera: a step also waits for each vehicle's CAMERA_TRACKING_GEO_STATUS
            (lockstep simulators and cameras that report IDLE every frame).
        setpoint_resend: re-send the last setpoint after this much vehicles' time, s.
        px4_stream_hz: PX4 OFFBOARD setpoint rate, Hz (>= 5).
        command_timeout, command_attempts: COMMAND_ACK wait per attempt, s, and attempts.
        detection_max_age: MQTT detections older than this (vehicles' clock) are dropped, s.
        detection_max_future: MQTT detections further ahead of the vehicles' clock than this
            are dropped, s.
        detection_sources: which detections go to the track estimator: CAMERA_TRACKING_GEO_STATUS
            (``mavlink``, the default) and the MQTT detections topic (``mqtt``). With both,
            a sighting that arrives both ways (the same source and frame time) is fused once
            and counted in ``detections_duplicate``.
        target_id: the one target the daemon tracks; MQTT detections of another
            ``target_id`` are refused (``other_target``).
        safe_mode: what UAVs are left in on exit or pause (LOITER).
        point_camera: point each guided UAV's camera mount at the target estimate
            (MAV_CMD_DO_SET_ROI_LOCATION), cleared with MAV_CMD_DO_SET_ROI_NONE when the
            UAV is paused, taken over or left on exit.
        planner_seed: the planner session's seed.
        tlog_dir: where the run's tlog goes (``--tlog`` overrides); tlog_max_bytes: segment
            size; tlog_buffer_bytes: the newest records kept in memory while the tlog cannot
            be written (disk full), bytes; older ones are dropped and counted.
        http: the operator's console (:class:`HttpSettings`; off unless ``bind`` is set).
    """

    # Loopback only, and not 14550, the port QGroundControl and MAVProxy take on the same
    # machine: the simulator sends to both (docs/gcs.md, "Watching alongside the daemon").
    mavlink: tuple[str, ...] = ("udpin:127.0.0.1:14551",)
    forward: tuple[str, ...] = ()
    forward_rate: float = 50.0
    profile: Literal["auto", "ardupilot", "px4", "position"] = "auto"
    vehicles: tuple[int, ...] = ()
    link_timeout: float = 3.0
    heartbeat_hz: float = 1.0
    streams: StreamRequest = field(default_factory=StreamRequest)
    step_grace: float = 0.25
    wait_for_camera: bool = True
    setpoint_resend: float = 1.5
    px4_stream_hz: float = 10.0
    command_timeout: float = 1.0
    command_attempts: int = 3
    detection_max_age: float = 5.0
    detection_max_future: float = 2.0
    detection_sources: tuple[Literal["mavlink", "mqtt"], ...] = ("mavlink",)
    target_id: int = 1
    safe_mode: Literal["loiter"] = "loiter"
    point_camera: bool = True
    planner_seed: int = 0
    tlog_dir: str = "runs"
    tlog_max_bytes: int = 64 * 1024 * 1024
    tlog_buffer_bytes: int = 16 * 1024 * 1024
    mqtt: MqttSettings = field(default_factory=MqttSettings)
    geofence: GeofenceSettings = field(default_factory=GeofenceSettings)
    signing: SigningSettings = field(default_factory=SigningSettings)
    http: HttpSettings = field(default_factory=HttpSettings)

    def __post_init__(self) -> None:
        if not self.mavlink:
            raise ConfigError("gcs.mavlink", "needs at least one link URL")
        for i, url in enumerate(self.mavlink):
            try:
                parse_link_url(url)
            except ValueError as exc:
                raise ConfigError(f"gcs.mavlink[{i}]", str(exc)) from None
        _check_forward(self.mavlink, self.forward)
        for name in ("forward_rate", "link_timeout", "heartbeat_hz", "step_grace",
                     "setpoint_resend", "command_timeout", "detection_max_age",
                     "detection_max_future"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"gcs.{name}", "must be a number > 0")
        if self.setpoint_resend >= 3.0:
            raise ConfigError("gcs.setpoint_resend", "must be < 3 s, ArduPlane's override "
                                                     "timeout")
        if self.px4_stream_hz < 5.0:
            raise ConfigError("gcs.px4_stream_hz", "PX4 OFFBOARD needs >= 5 Hz")
        if self.command_attempts < 1:
            raise ConfigError("gcs.command_attempts", "must be >= 1")
        if len(set(self.vehicles)) != len(self.vehicles) or not all(
                1 <= s <= 255 for s in self.vehicles):
            raise ConfigError("gcs.vehicles", "system ids must be distinct, 1..255")
        if not (math.isfinite(self.mqtt.status_hz) and self.mqtt.status_hz > 0):
            raise ConfigError("gcs.mqtt.status_hz", "must be > 0")
        if not 1 <= self.mqtt.port <= 65535:
            raise ConfigError("gcs.mqtt.port", "must be 1..65535")
        if self.mqtt.max_payload < 64:
            raise ConfigError("gcs.mqtt.max_payload", "must be >= 64 bytes")
        if not (0 < self.mqtt.reconnect_initial <= self.mqtt.reconnect_max
                and math.isfinite(self.mqtt.reconnect_max)):
            raise ConfigError("gcs.mqtt.reconnect_initial",
                              "needs 0 < reconnect_initial <= reconnect_max")
        self.mqtt.check_account("gcs.mqtt")
        if not 0 <= self.signing.link_id <= 255:
            raise ConfigError("gcs.signing.link_id", "must be 0..255")
        if not all(0 <= i < 2**24 for i in self.signing.unsigned_message_ids):
            raise ConfigError("gcs.signing.unsigned_message_ids", "message ids are 0..2^24-1")
        if self.tlog_max_bytes < 1:
            raise ConfigError("gcs.tlog_max_bytes", "must be >= 1 (bytes per tlog segment)")
        if self.tlog_buffer_bytes < 1:
            raise ConfigError("gcs.tlog_buffer_bytes", "must be >= 1 (bytes of tlog records "
                                                      "kept while the log cannot be written)")
        if self.planner_seed < 0:
            raise ConfigError("gcs.planner_seed", "must be >= 0 (a numpy SeedSequence seed)")
        _check_geofence(self.geofence)
        _check_http(self.http)
        check_topic_level(self.mqtt.prefix, "gcs.mqtt.prefix", levels=True)
        if self.mqtt.target != "+":
            check_topic_level(self.mqtt.target, "gcs.mqtt.target", levels=False)
            if self.mqtt.target != str(self.target_id):
                raise ConfigError("gcs.mqtt.target", f"{self.mqtt.target!r}: must be + or "
                                                     f"gcs.target_id ({self.target_id})")
        if not 0 <= self.target_id < 2**64:
            raise ConfigError("gcs.target_id", "must be 0..2^64-1 (a detection's target_id)")
        if not self.detection_sources or len(set(self.detection_sources)) != len(
                self.detection_sources):
            raise ConfigError("gcs.detection_sources", "needs mavlink, mqtt or both, once each")


def _check_http(http: HttpSettings) -> None:
    address = http.address()
    if not (math.isfinite(http.push_hz) and 5.0 <= http.push_hz <= 60.0):
        raise ConfigError("gcs.http.push_hz", "must be 5..60 Hz (the page is live at 5 Hz "
                                              "and more)")
    if address is not None and not _loopback(address[0]) and http.token_file is None:
        # A token made at start is shown in the log only: fine for the operator at this
        # machine, not for a console other hosts can reach (docs/security.md).
        raise ConfigError("gcs.http.token_file", f"needed to serve the console on "
                                                 f"{address[0]}, which is not loopback")


def _endpoint(url: LinkUrl) -> tuple[str, object] | None:
    """What two links must not share: a serial device, or a network host and port (None
    for port 0, which the OS picks afresh for each socket)."""
    if isinstance(url, SerialUrl):
        return ("serial", url.device)
    return ("net", (url.host.lower(), url.port)) if url.port else None


def _check_forward(mavlink: tuple[str, ...], forward: tuple[str, ...]) -> None:
    """Each ``gcs.forward`` URL parses, and none is a vehicle link's address or another
    forward's: a forward that points at a vehicle link would send the vehicles' frames back
    into the daemon, which would forward them again, for ever."""
    vehicles = {_endpoint(parse_link_url(url)) for url in mavlink}
    seen: set[tuple[str, object] | None] = set()
    for i, url in enumerate(forward):
        try:
            parsed = parse_link_url(url)
        except ValueError as exc:
            raise ConfigError(f"gcs.forward[{i}]", str(exc)) from None
        endpoint = _endpoint(parsed)
        if endpoint is None:
            continue
        if endpoint in vehicles:
            raise ConfigError(f"gcs.forward[{i}]", f"{url} is a vehicle link's address "
                                                   "(gcs.mavlink): give the other ground "
                                                   "station's own port")
        if endpoint in seen:
            raise ConfigError(f"gcs.forward[{i}]", f"{url} is given twice")
        seen.add(endpoint)


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any address


def unprotected_inputs(gcs: GcsSettings) -> list[str]:
    """What in ``gcs`` lets someone without a key or an account in: one line each, for the
    daemon's start-up warnings (docs/security.md, "Starting from a secure configuration").

    Unsigned MAVLink (no ``signing.key_file``, or ``accept_unsigned``), an anonymous MQTT
    account, MQTT without TLS, and each link listening on an address other than loopback.
    """
    out = []
    if gcs.signing.key_file is None:
        out.append("MAVLink links are not signed (gcs.signing.key_file is null): anyone who "
                   "can reach a link can send commands, vehicles and positions")
    elif gcs.signing.accept_unsigned:
        out.append("MAVLink signing accepts unsigned packets (gcs.signing.accept_unsigned)")
    if gcs.mqtt.host is not None:
        if gcs.mqtt.username is None:
            out.append(f"MQTT {gcs.mqtt.host}:{gcs.mqtt.port} is anonymous (gcs.mqtt.username "
                       "is null): the broker cannot tell operators from anyone else")
        if gcs.mqtt.tls_ca is None:
            out.append(f"MQTT {gcs.mqtt.host}:{gcs.mqtt.port} is not encrypted (gcs.mqtt.tls_ca "
                       "is null): passwords, commands and detections cross in clear")
    for key, urls, what in (("gcs.mavlink", gcs.mavlink, "is heard"),
                            ("gcs.forward", gcs.forward, "can command the vehicles")):
        for i, url in enumerate(urls):
            link = parse_link_url(url)
            if isinstance(link, UdpInUrl | TcpInUrl) and not _loopback(link.host):
                out.append(f"{key}[{i}] {url} listens on a non-loopback address: any host "
                           f"that can reach it {what}")
    address = gcs.http.address()
    if address is not None and not _loopback(address[0]):
        out.append(f"the console on {address[0]}:{address[1]} is plain HTTP: its token and "
                   "commands cross in clear unless a TLS proxy is in front (docs/security.md)")
    return out


def gcs_settings(settings: Settings) -> GcsSettings:
    """Parse the ``gcs:`` section of a loaded configuration; errors name file and field."""
    try:
        return dataclass_from_mapping(GcsSettings, settings.section("gcs"), "gcs")
    except ConfigError as exc:
        where = settings.path or "<defaults>"
        raise ConfigError(f"{where}: {exc.field}", exc.reason) from None


# The information levels whose prediction moves the target along the roads (paper section
# 4, Alg. 3): every level but ``none``, whose disk (Eq. 16-20) needs no road.
ROAD_LEVELS: tuple[str, ...] = ("dynamics", "road", "all")


def check_level_on_map(level: str, city: CityMap, *, field: str, map_name: str) -> None:
    """Refuse an information level that can never plan on ``city``.

    :meth:`planner.prediction.Predictor.predict` raises at every step of a road level on a
    map without a road cell (a cell whose centre lies on a road): no segment, or roads too
    narrow for the cells. The map loader accepts such a map, so the programs check the
    level against it before they start, and the daemon before it switches level.

    Args:
        level: the information level (``planner.prediction.level``).
        city: the map.
        field: the configuration path or option that set ``level``, for the error.
        map_name: the map as the user knows it ("the map FILE"), for the error.

    Raises:
        ConfigError: ``level`` is a road level and ``city`` has no road cell; names ``field``.
    """
    if level in ROAD_LEVELS and (not city.roads.segments or city.cells.road_cells.size == 0):
        raise ConfigError(field, f"{level!r} needs a map with roads; {map_name} has none "
                                 "(no cell centre lies on a road)")


def check_planner_level(settings: Settings, city: CityMap, map_file: str | None) -> None:
    """:func:`check_level_on_map` for the configured ``planner.prediction.level`` of a
    program's settings, on the map it loaded (``map_file``, or the generated city)."""
    where = settings.path or "<defaults>"
    check_level_on_map(settings.planner.prediction.level, city,
                       field=f"{where}: planner.prediction.level",
                       map_name=f"the map {map_file}" if map_file else
                       f"the generated city (map.seed {settings.map.seed})")


def vehicle_altitude(planner: PlannerConfig, index: int) -> float:
    """Height of the ``index``-th vehicle, m: ``planner.uav.altitude(index)``, the height the
    in-process campaign and bench fly it at (``planner.uav.altitudes`` in turn, each further
    repetition stacked above the last)."""
    return planner.uav.altitude(index)


# An operating area drawn by hand has tens of vertices; 10000 are checked in about 3 s.
MAX_FENCE_VERTICES = 10_000


def _check_simple(poly: np.ndarray) -> None:
    """Raise ConfigError when two non-adjacent edges of ``poly`` (N, 2) cross or touch: a
    self-intersecting boundary has no single inside. Each edge is tested against all later
    ones at once (the pairwise Python loop took 37 s for 3000 vertices)."""
    n = len(poly)
    a, b = poly, np.roll(poly, -1, axis=0)  # edge k runs from a[k] to b[k]

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return np.asarray((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                          - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    def on(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return np.asarray((np.minimum(p[..., 0], q[..., 0]) <= r[..., 0])
                          & (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]))
                          & (np.minimum(p[..., 1], q[..., 1]) <= r[..., 1])
                          & (r[..., 1] <= np.maximum(p[..., 1], q[..., 1])))

    for i in range(n):
        # Edges j > i + 1, without n - 1 when i = 0: adjacent edges share a vertex.
        j = np.arange(i + 2, n - 1 if i == 0 else n)
        if j.size == 0:
            continue
        p1, p2, q1, q2 = a[i], b[i], a[j], b[j]
        d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
        d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
        meets = ((((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0)))
                 & (((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))) | (
                     ((d1 == 0) & on(q1, q2, p1)) | ((d2 == 0) & on(q1, q2, p2))
                     | ((d3 == 0) & on(p1, p2, q1)) | ((d4 == 0) & on(p1, p2, q2)))
        if meets.any():
            raise ConfigError("gcs.geofence.polygon",
                              f"edges {i} and {int(j[np.argmax(meets)])} cross: the boundary "
                              "must not intersect itself")


def _polygon(g: GeofenceSettings) -> np.ndarray:
    assert g.polygon is not None
    try:
        poly = np.array([list(p) for p in g.polygon], dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("gcs.geofence.polygon", "vertices are [x, y] pairs") from None
    if poly.ndim != 2 or poly.shape[1] != 2:
        raise ConfigError("gcs.geofence.polygon", "vertices are [x, y] pairs")
    if not np.isfinite(poly).all():
        raise ConfigError("gcs.geofence.polygon", "vertices must be finite numbers")
    if len(poly) < 3:
        raise ConfigError("gcs.geofence.polygon", "needs at least 3 [x, y] vertices")
    if len(poly) > MAX_FENCE_VERTICES:  # the simplicity test is quadratic in them
        raise ConfigError("gcs.geofence.polygon",
                          f"has {len(poly)} vertices, more than {MAX_FENCE_VERTICES}")
    _check_simple(poly)
    return poly


def _check_geofence(g: GeofenceSettings) -> None:
    """Every ``gcs.geofence`` field in range (the polygon's area is Geofence's check)."""
    if g.polygon is not None:
        _polygon(g)
    # A negative margin would turn the rectangle inside out (and, past half the map's size,
    # enlarge it): an area inside the map is given as a polygon instead.
    if not (math.isfinite(g.margin) and g.margin >= 0):
        raise ConfigError("gcs.geofence.margin", "must be a number >= 0 (m); for an area "
                                                 "inside the map give a polygon")
    if not (math.isfinite(g.min_altitude) and g.min_altitude >= 0):
        raise ConfigError("gcs.geofence.min_altitude", "must be a number >= 0 (m above home)")
    if not (math.isfinite(g.min_separation) and g.min_separation >= 0):
        raise ConfigError("gcs.geofence.min_separation", "must be a number >= 0")
    if not (math.isfinite(g.building_clearance) and g.building_clearance >= 0):
        raise ConfigError("gcs.geofence.building_clearance", "must be a number >= 0 (m)")
    if g.buffer is not None and not (math.isfinite(g.buffer) and g.buffer >= 0):
        raise ConfigError("gcs.geofence.buffer", "must be a number >= 0")


def geofence_for(gcs: GcsSettings, city: CityMap, planner: PlannerConfig) -> Geofence:
    """The operating area of the settings (the map's extent plus margin when unset).

    Raises:
        ConfigError: a geofence field is out of range (names it).
    """
    g = gcs.geofence
    if g.polygon is not None:
        poly = _polygon(g)
    else:
        x0, y0, x1, y1 = city.extent
        m = g.margin
        poly = np.array([[x0 - m, y0 - m], [x1 + m, y0 - m], [x1 + m, y1 + m], [x0 - m, y1 + m]])
    fence = Geofence(poly, min_altitude=g.min_altitude)
    n = max(len(gcs.vehicles), len(planner.uav.altitudes))
    tallest = city.max_building_height
    for i in range(n):
        altitude = vehicle_altitude(planner, i)
        fence.check_altitude(altitude, f"planner.uav.altitudes[{i}]")
        # The UAVs fly level over the whole town (paper section 3: constant altitude), so
        # each must clear its tallest building, with room for the height data's error.
        if altitude - tallest < g.building_clearance:
            raise ConfigError(f"planner.uav.altitudes[{i}]",
                              f"{altitude:g} m clears the map's tallest building "
                              f"({tallest:g} m) by {altitude - tallest:g} m, less than "
                              f"gcs.geofence.building_clearance {g.building_clearance:g} m")
    if not (math.isfinite(g.min_separation) and g.min_separation >= 0):
        raise ConfigError("gcs.geofence.min_separation", "must be a number >= 0")
    alts = [vehicle_altitude(planner, i) for i in range(max(n, 2))]
    for i in range(len(alts)):
        for j in range(i):
            if abs(alts[i] - alts[j]) < g.min_separation:
                raise ConfigError("planner.uav.altitudes",
                                  f"vehicles {j} and {i} fly {abs(alts[i] - alts[j]):g} m apart"
                                  f", less than gcs.geofence.min_separation "
                                  f"{g.min_separation:g} m")
    return fence


def envelope_for(gcs: GcsSettings, city: CityMap, planner: PlannerConfig, *,
                 bank_limit: float) -> Geofence:
    """The safety envelope the daemon applies to every command (:func:`geofence_for`, with
    the UAVs' bank limit, rad, for the turn back and the buffer for its room)."""
    fence = geofence_for(gcs, city, planner)
    g = gcs.geofence
    buffer = 2.0 * planner.uav.r_min if g.buffer is None else g.buffer
    if not (math.isfinite(buffer) and buffer >= 0):
        raise ConfigError("gcs.geofence.buffer", "must be a number >= 0")
    return Geofence(fence.polygon, min_altitude=fence.min_altitude, bank_limit=bank_limit,
                    buffer=buffer)
