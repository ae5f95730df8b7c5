"""Target track estimation: a constant-velocity Kalman filter with gating.

Every caller (daemon, campaign, tests) estimates the target the same way, through this
filter inside :class:`planner.session.PlannerSession`. State [x, y, vx, vy] in the map frame
(m, m/s); process noise is white acceleration with spectral density ``accel_psd``.
"""

from __future__ import annotations

import math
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
        reset_after_rejects: consecutive gated detections that re-initialise the track.
        manoeuvre_scale: process-noise factor of the manoeuvre retry (ours: 25, i.e. ~15 m/s²).
    """

    accel_psd: float = 9.0
    initial_speed_sigma: float = 10.0
    gate: float = CHI2_2DOF_999
    reset_after_rejects: int = 3
    manoeuvre_scale: float = 25.0


@dataclass(frozen=True)
class TrackUpdate:
    """What one detection did: ``accepted`` or why not (``stale``, ``gated``)."""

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
        self.accepted = 0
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
        """Fuse one detection (Kalman update with a position measurement, R = σ²·I)."""
        if self._x is None:
            self.initialise(det.t, (det.x, det.y), position_sigma=max(det.sigma, 0.1))
            self.accepted += 1
            return TrackUpdate(True, "initialised")
        if det.t < self._t - 1e-9:
            self.rejected["stale"] += 1
            return TrackUpdate(False, "stale")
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
        if d2 > self.params.gate:
            self._rejects += 1
            if self._rejects >= self.params.reset_after_rejects:
                self.initialise(det.t, (det.x, det.y), position_sigma=max(det.sigma, 0.1))
                self.accepted += 1
                return TrackUpdate(True, "reset", d2)
            self.rejected["gated"] += 1
            return TrackUpdate(False, "gated", d2)
        k = p @ h.T @ np.linalg.inv(s)
        self._x = x + k @ innov
        self._p = (_I4 - k @ h) @ p
        self._p = (self._p + self._p.T) / 2.0
        self._t = det.t
        self._last_detection_t = det.t
        self._rejects = 0
        self.accepted += 1
        return TrackUpdate(True, "", d2)

    @property
    def position(self) -> Float:
        assert self._x is not None
        return self._x[:2].copy()

    @property
    def velocity(self) -> Float:
        assert self._x is not None
        return self._x[2:].copy()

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
    min_travel: float = 8.0,
    margin: float = 6.0,
    min_alignment: float = 0.5,
    agree: float = 0.866,
) -> tuple[Float, Float] | None:
    """The road-constrained state of a target the filter lags behind (cooperative mode).

    Ours, no equation of the paper: the constant-velocity filter's velocity keeps pointing
    along the old street for seconds after a turn, and the prediction (Alg. 3) snaps the
    estimate to the segment best aligned with that velocity (docs/cooperative.md, "Where the
    misses come from"). Here the segment is the one of the latest detection, the direction
    of travel on it the displacement from the most recent earlier detection at least
    ``min_travel`` away (within ``window``), and the speed the filter's.

    Args:
        fixes: (n, 3) the accepted detections (t, x, y), oldest first.
        position, velocity: (2,) the filter's estimate, m and m/s.
        seg_start, seg_end: (S, 2) the road segments' end points, m.
        window: s, how far back a detection may set the direction.
        min_travel: m, the least displacement that sets it (3 m detections).
        margin: m, segments this much farther than the nearest one to the latest detection
            are candidates too, told apart by the direction (at an intersection).
        min_alignment: |cos| of the displacement on the chosen segment below which the
            direction is left to the filter.
        agree: a filter velocity within acos(agree) (30°) of the direction found is kept
            as it is: only a lagging estimate is replaced.

    Returns:
        (position, velocity): the place on the segment's centreline (the filter's, when it
        already lies on that segment, else the latest detection's) and the filter's speed
        along the segment; None when the detections cannot tell (too few, too little travel,
        across the segment) or the filter already agrees with them.
    """
    fixes = np.asarray(fixes, dtype=float)
    if fixes.ndim != 2 or fixes.shape[0] < 2:
        return None
    t_last, last = float(fixes[-1, 0]), fixes[-1, 1:3]
    heading: Float | None = None
    for k in range(fixes.shape[0] - 2, -1, -1):  # the most recent first: the shortest memory
        if t_last - float(fixes[k, 0]) > window:
            break
        d = last - fixes[k, 1:3]
        travel = float(np.hypot(d[0], d[1]))
        if travel >= min_travel:
            heading = d / travel
            break
    if heading is None:
        return None
    ab = seg_end - seg_start  # (S, 2)
    length = np.hypot(ab[:, 0], ab[:, 1])
    unit = ab / np.maximum(length, 1e-9)[:, None]

    def distances(p: Float) -> tuple[Float, Float]:
        along = np.einsum("ij,ij->i", p[None, :] - seg_start, unit)
        foot = seg_start + np.clip(along, 0.0, length)[:, None] * unit
        return np.hypot(*(p[None, :] - foot).T), along

    dist, along_last = distances(last)
    candidate = (dist <= dist.min() + margin).nonzero()[0]
    align = np.abs(unit[candidate] @ heading)
    best = candidate[align == align.max()]
    seg = int(best[np.argmin(dist[best])])
    cos = float(unit[seg] @ heading)
    if abs(cos) < min_alignment:
        return None
    speed = float(np.hypot(velocity[0], velocity[1]))
    new_velocity = math.copysign(speed, cos) * unit[seg]
    if speed > 0.0 and float(new_velocity @ velocity) >= agree * speed * speed:
        return None
    dist_filter, along_filter = distances(np.asarray(position, dtype=float))
    on_segment = dist_filter[seg] <= dist_filter.min() + 1e-9 and along_filter[seg] >= 0.0
    s = float(along_filter[seg] if on_segment and along_filter[seg] <= length[seg]
              else along_last[seg])
    # Kept 1 m inside the segment: at its very end the arm across the node would tie with it.
    s = min(max(s, 1.0), max(float(length[seg]) - 1.0, 1.0))
    return seg_start[seg] + s * unit[seg], new_velocity
