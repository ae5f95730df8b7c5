"""Target track estimation: a constant-velocity Kalman filter with gating.

Every caller (daemon, campaign, tests) estimates the target the same way, through this
filter inside :class:`planner.session.PlannerSession`. State [x, y, vx, vy] in the map frame
(m, m/s); process noise is white acceleration with spectral density ``accel_psd``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Detection", "TrackEstimator", "TrackParams", "TrackUpdate", "road_constrained_state"]

Float = NDArray[np.float64]

# χ² with 2 degrees of freedom, 99.9 %: the default innovation gate.
CHI2_2DOF_999 = 13.815510557964274

# The measurement matrix: the position of the state [x, y, vx, vy].
_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
_H.setflags(write=False)
_I2 = np.eye(2)
_I2.setflags(write=False)
_I4 = np.eye(4)
_I4.setflags(write=False)


@dataclass(frozen=True, kw_only=True)
class Detection:
    """A timestamped target detection in the map frame.

    Attributes:
        t: s, on the vehicles' clock (the planner's time base).
        x, y: m, map frame.
        sigma: 1σ position accuracy per axis, m.
        vx, vy: optional measured velocity, m/s (not fused; kept for the record).
        source: id of the UAV (or pipeline) that saw the target.
    """

    t: float
    x: float
    y: float
    sigma: float = 3.0
    vx: float | None = None
    vy: float | None = None
    source: int = 0


@dataclass(frozen=True, kw_only=True)
class TrackParams:
    """Filter tuning.

    Attributes:
        accel_psd: white-acceleration spectral density q, m²/s³ (ours: 9, i.e. ~3 m/s²).
        initial_speed_sigma: 1σ of the unknown initial velocity, m/s (ours: 10).
        gate: Mahalanobis² innovation gate (ours: χ²₂ 99.9 % = 13.8).
        reset_after_rejects: consecutive gated detections before the track may re-initialise.
        reset_sources: how many distinct sources must have reported out-of-gate detections
            that agree with each other (each within the gate of a track started at the
            newest) for the re-initialisation (ours: 2). One source alone never moves the
            track out of its gate, however often it reports: that takes a second source or
            a cue (:meth:`TrackEstimator.initialise`).
        reset_window: how far apart in time agreeing out-of-gate detections may be, s.
        manoeuvre_scale: process-noise factor of the manoeuvre retry (ours: 25, i.e. ~15 m/s²).
    """

    accel_psd: float = 9.0
    initial_speed_sigma: float = 10.0
    gate: float = CHI2_2DOF_999
    reset_after_rejects: int = 3
    reset_sources: int = 2
    reset_window: float = 3.0
    manoeuvre_scale: float = 25.0

    def __post_init__(self) -> None:
        if self.reset_sources < 2:
            raise ValueError(f"reset_sources must be >= 2, not {self.reset_sources}: one "
                             "source alone must not move the track out of its gate")
        if not (math.isfinite(self.reset_window) and self.reset_window > 0):
            raise ValueError(f"reset_window must be a number > 0, not {self.reset_window}")


@dataclass(frozen=True)
class TrackUpdate:
    """What one detection did: ``accepted`` (``reason`` ``initialised``, ``reset`` or empty)
    or why not (``stale``, ``gated``)."""

    accepted: bool
    reason: str = ""
    mahalanobis2: float = 0.0


class TrackEstimator:
    """Constant-velocity Kalman filter; time is passed in, never read.

    The estimate is ``None`` until the first detection (or :meth:`initialise`).
    """

    def __init__(self, params: TrackParams | None = None) -> None:
        self.params = params or TrackParams()
        self._x: Float | None = None  # (4,)
        self._p: Float | None = None  # (4, 4)
        self._t = -math.inf
        self._last_detection_t = -math.inf
        self._rejects = 0
        # Out-of-gate detections since the last accepted one, by source, the newest few of
        # each: a flood from one source cannot push another source's out.
        self._outliers: dict[int, deque[Detection]] = {}
        self.accepted = 0
        self.resets = 0  # re-initialisations by agreeing out-of-gate sources
        self.rejected: dict[str, int] = {"stale": 0, "gated": 0}

    @property
    def initialised(self) -> bool:
        return self._x is not None

    @property
    def t(self) -> float:
        """Time of the current estimate, s."""
        return self._t

    @property
    def last_detection_t(self) -> float:
        return self._last_detection_t

    def initialise(
        self, t: float, position: ArrayLike, velocity: ArrayLike = (0.0, 0.0), *,
        position_sigma: float = 3.0, velocity_sigma: float | None = None,
    ) -> None:
        """Start (or restart) the track at a known state."""
        vs = self.params.initial_speed_sigma if velocity_sigma is None else velocity_sigma
        self._x = np.concatenate([np.asarray(position, float), np.asarray(velocity, float)])
        self._p = np.diag([position_sigma**2] * 2 + [vs**2] * 2)
        self._t = t
        self._last_detection_t = t
        self._rejects = 0
        self._outliers.clear()

    def _predicted(self, t: float, *, q_scale: float = 1.0) -> tuple[Float, Float]:
        assert self._x is not None and self._p is not None
        dt = max(0.0, t - self._t)
        f = np.array([[1.0, 0.0, dt, 0.0], [0.0, 1.0, 0.0, dt],
                      [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        q = self.params.accel_psd * q_scale
        # White-acceleration noise per axis, [[dt³/3, dt²/2], [dt²/2, dt]]·q, on (x, vx)
        # and on (y, vy).
        a, b, c = dt**3 / 3 * q, dt**2 / 2 * q, dt * q
        qm = np.array([[a, 0.0, b, 0.0], [0.0, a, 0.0, b], [b, 0.0, c, 0.0], [0.0, b, 0.0, c]])
        return f @ self._x, f @ self._p @ f.T + qm

    def predict_to(self, t: float) -> None:
        """Advance the estimate to time ``t`` (no-op for a past time)."""
        if self._x is None or t <= self._t:
            return
        self._x, self._p = self._predicted(t)
        self._t = t

    def update(self, det: Detection) -> TrackUpdate:
        """Fuse one detection (Kalman update with a position measurement, R = σ²·I).

        A detection outside the gate is kept as an outlier. It re-initialises the track at
        itself when it is the ``reset_after_rejects``-th in a row and out-of-gate detections
        of ``reset_sources - 1`` other sources, within ``reset_window`` s, agree with it;
        otherwise it is ``gated``.
        """
        if self._x is None:
            self.initialise(det.t, (det.x, det.y), position_sigma=max(det.sigma, 0.1))
            self.accepted += 1
            return TrackUpdate(True, "initialised")
        if det.t < self._t - 1e-9:
            self.rejected["stale"] += 1
            return TrackUpdate(False, "stale")
        d2 = self._fuse(det)
        if d2 <= self.params.gate:
            self._rejects = 0
            self._outliers.clear()
            self.accepted += 1
            return TrackUpdate(True, "", d2)
        self._rejects += 1
        if self._rejects >= self.params.reset_after_rejects and self._agreeing(det):
            self.initialise(det.t, (det.x, det.y), position_sigma=max(det.sigma, 0.1))
            self.resets += 1
            self.accepted += 1
            return TrackUpdate(True, "reset", d2)
        kept = self._outliers.setdefault(det.source, deque(maxlen=8))
        kept.append(det)
        self.rejected["gated"] += 1
        return TrackUpdate(False, "gated", d2)

    def _gate_d2(self, det: Detection) -> tuple[float, Float, Float, Float, Float]:
        """Mahalanobis² of ``det`` against the track predicted to its time, with the
        predicted state and covariance, the innovation and its covariance."""
        h = _H
        r = _I2 * max(det.sigma, 0.1) ** 2
        z = np.array([det.x, det.y])
        # A car turning at an intersection accelerates far beyond the cruise process noise
        # (v²/R_min^T is 20 m/s² at 15 m/s). A detection outside the gate is first retried
        # as a manoeuvre, with the process noise raised by ``manoeuvre_scale``; only what
        # fails that too is gated as an outlier.
        for q_scale in (1.0, self.params.manoeuvre_scale):
            x, p = self._predicted(det.t, q_scale=q_scale)
            innov = z - h @ x
            s = h @ p @ h.T + r
            d2 = float(innov @ np.linalg.solve(s, innov))
            if d2 <= self.params.gate:
                break
        return d2, x, p, innov, s

    def _fuse(self, det: Detection) -> float:
        """The Kalman update with ``det`` when it is within the gate; its Mahalanobis²."""
        d2, x, p, innov, s = self._gate_d2(det)
        if d2 > self.params.gate:
            return d2
        h = _H
        k = p @ h.T @ np.linalg.inv(s)
        self._x = x + k @ innov
        self._p = (_I4 - k @ h) @ p
        self._p = (self._p + self._p.T) / 2.0
        self._t = det.t
        self._last_detection_t = det.t
        return d2

    def _agreeing(self, det: Detection) -> bool:
        """Whether out-of-gate detections of ``reset_sources - 1`` sources other than
        ``det``'s, at most ``reset_window`` s before it, lie within the gate of a track
        started at ``det`` (as the re-initialisation would start it)."""
        window = self.params.reset_window
        for source in [s for s, kept in self._outliers.items()
                       if not kept or kept[-1].t < det.t - window]:
            del self._outliers[source]
        probe = TrackEstimator(self.params)
        probe.initialise(det.t, (det.x, det.y), position_sigma=max(det.sigma, 0.1))
        # Time runs backwards for the probe, which the motion model does not mind: the
        # prediction's uncertainty grows with |dt| either way.
        agreeing = set()
        for source, kept in self._outliers.items():
            if source == det.source:
                continue
            for d in kept:
                if det.t - window <= d.t <= det.t + 1e-9 and probe._gate_to(d):
                    agreeing.add(source)
                    break
        return len(agreeing) >= self.params.reset_sources - 1

    def _gate_to(self, det: Detection) -> bool:
        """Whether ``det`` is within the gate of this track at ``|det.t - t|`` from it."""
        there = Detection(t=self._t + abs(det.t - self._t), x=det.x, y=det.y, sigma=det.sigma,
                          source=det.source)
        return self._gate_d2(there)[0] <= self.params.gate

    @property
    def position(self) -> Float:
        assert self._x is not None
        return self._x[:2].copy()

    @property
    def velocity(self) -> Float:
        assert self._x is not None
        return self._x[2:].copy()

    @property
    def position_covariance(self) -> Float:
        """The (2, 2) position block of the state covariance, m²."""
        assert self._p is not None
        return self._p[:2, :2].copy()

    @property
    def position_sigma(self) -> float:
        """RMS 1σ of the position, m."""
        assert self._p is not None
        return float(math.sqrt(max(0.0, (self._p[0, 0] + self._p[1, 1]) / 2.0)))


def road_constrained_state(
    fixes: Float,
    position: Float,
    velocity: Float,
    seg_start: Float,
    seg_end: Float,
    *,
    window: float = 3.0,
    node_radius: float = 10.0,
    corridor: float = 12.0,
    min_travel: float = 8.0,
    agree: float = 0.866,
) -> tuple[Float, Float] | None:
    """The road-constrained state of a target the filter lags behind (cooperative mode).

    Ours, no equation of the paper: the constant-velocity filter's velocity keeps pointing
    along the old street for seconds after a turn, and the prediction (Alg. 3) snaps the
    estimate to the segment best aligned with that velocity (docs/cooperative.md, "Where the
    misses come from"). Here the segment is the one of the latest detection, once it is
    mid-block (farther than ``node_radius`` from both ends: in an intersection the arms
    cannot be told apart); the direction on it is the sign of the least-squares slope of
    the along-segment place of the recent detections on it (lateral noise left out); the
    speed is the filter's.

    Args:
        fixes: (n, 3) the accepted detections (t, x, y), oldest first.
        position, velocity: (2,) the filter's estimate, m and m/s.
        seg_start, seg_end: (S, 2) the road segments' end points, m.
        window: s, how far back a detection may set the direction.
        node_radius: m, the latest detection must lie this far from both ends of its segment.
        corridor: m, a detection this close to the segment's centreline counts as on it
            (half the road width plus the detection noise).
        min_travel: m, the least travel the fitted slope must give over the detections' span.
        agree: a filter velocity within acos(agree) (30°) of the direction found is kept
            as it is: only a lagging estimate is replaced.

    Returns:
        (position, velocity): the place on the segment's centreline (the filter's, when it
        already lies on that segment, else the latest detection's) and the filter's speed
        along the segment; None when the detections cannot tell (too few or too close in
        time, too little travel, at an intersection) or the filter already agrees.
    """
    fixes = np.asarray(fixes, dtype=float)
    if fixes.ndim != 2 or fixes.shape[0] < 2:
        return None
    ab = seg_end - seg_start  # (S, 2)
    length = np.hypot(ab[:, 0], ab[:, 1])
    unit = ab / np.maximum(length, 1e-9)[:, None]

    def distances(p: Float) -> tuple[Float, Float]:
        """(S,) distance to each centreline and (S,) unclipped place along it, m."""
        along_s = np.einsum("ij,ij->i", p[None, :] - seg_start, unit)
        foot = seg_start + np.clip(along_s, 0.0, length)[:, None] * unit
        return np.hypot(*(p[None, :] - foot).T), along_s

    dist_last, along_last = distances(fixes[-1, 1:3])
    seg = int(np.argmin(dist_last))
    if not node_radius <= along_last[seg] <= length[seg] - node_radius:
        return None
    recent = fixes[fixes[:, 0] >= fixes[-1, 0] - window]
    rel = recent[:, 1:3] - seg_start[seg]
    lateral = np.abs(rel @ np.array([-unit[seg, 1], unit[seg, 0]]))
    on = recent[lateral <= corridor]
    if on.shape[0] < 2:
        return None
    ts = on[:, 0] - on[:, 0].mean()
    span = float(ts.max() - ts.min())
    sxx = float(ts @ ts)
    if span <= 0.0 or sxx <= 0.0:
        return None
    slope = float(ts @ ((on[:, 1:3] - seg_start[seg]) @ unit[seg])) / sxx  # m/s along
    if abs(slope) * span < min_travel:
        return None
    speed = float(np.hypot(velocity[0], velocity[1]))
    new_velocity = math.copysign(speed, slope) * unit[seg]
    if speed > 0.0 and float(new_velocity @ velocity) >= agree * speed * speed:
        return None
    dist_filter, along_filter = distances(np.asarray(position, dtype=float))
    on_segment = (int(np.argmin(dist_filter)) == seg
                  and 0.0 <= along_filter[seg] <= length[seg])
    s_on = float(along_filter[seg] if on_segment else along_last[seg])
    s_on = min(max(s_on, 0.0), float(length[seg]))
    return seg_start[seg] + s_on * unit[seg], new_velocity
