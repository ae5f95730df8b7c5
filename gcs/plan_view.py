"""What one planning step produced, as a JSON document for people: the console and replay.

The operator's console draws it live and ``persense gcs --tlog`` records it beside the tlog,
so that a replay shows what the planner thought at each step. It holds, in the map frame:

- ``estimate``: the target estimate the prediction started from, with the track filter's
  2 × 2 position covariance (``cov``: [σxx², σxy, σyy²], m²) for the uncertainty ellipse,
  and ``lost_for``, the time since the last sighting (paper section 4);
- ``detections``: the step's detections and what the track filter did with each;
- ``paths``: each planned UAV's predicted path under its command (Eq. 38), by system id;
- ``prediction``: the probability map of Eq. 15 over the horizon, one list of occupied
  cells per step m = 1..k* (cell centre x, y and P(c, m)), cells below ``min_probability``
  left out so that a step stays a few kilobytes;
- ``predicted_visibility``: the guidance's expected probability that some UAV sees the
  target, averaged over the horizon.

Pure: no I/O, no clock. Numbers are rounded to what a map shows (0.1 m, 10⁻⁴), which keeps
a recorded hour of steps small and the document free of NaN and infinities.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner.session import PlanStep
from planner.tracking import Detection, TrackUpdate

__all__ = ["VIEW_VERSION", "plan_view", "step_seen"]

#: Bumped when a key changes meaning; a replay refuses a side record of another version.
VIEW_VERSION = 1

_M = 1  # decimals of metres
_P = 4  # decimals of probabilities


def _m(x: float) -> float | None:
    return round(float(x), _M) if math.isfinite(x) else None


def plan_view(plan: PlanStep, *, vehicles: Sequence[int],
              covariance: np.ndarray | None,
              detections: Sequence[tuple[Detection, TrackUpdate]],
              cell_size: float, dt: float, min_probability: float = 1e-3) -> dict[str, Any]:
    """The JSON document of one planning step.

    Args:
        plan: the step.
        vehicles: the system id of each UAV planned in it, in the order of ``plan.commands``.
        covariance: the track filter's (2, 2) position covariance after the step, m², or None
            without a track.
        detections: the step's detections with the filter's verdict on each, in fusion order.
        cell_size: the map's cell side, m (the heat layer's tile).
        dt: the planning step ΔT, s (the horizon's step).
        min_probability: cells with a smaller P(c, m) are left out of ``prediction``.
    """
    doc: dict[str, Any] = {"version": VIEW_VERSION, "t": round(plan.t, 3)}
    e = plan.estimate
    if e is None:
        doc["estimate"] = None
    else:
        cov = None
        if covariance is not None:
            c = np.asarray(covariance, dtype=float)
            cov = [round(float(c[0, 0]), 2), round(float(c[0, 1]), 2), round(float(c[1, 1]), 2)]
        doc["estimate"] = {
            "t": round(e.t, 3), "x": _m(e.position[0]), "y": _m(e.position[1]),
            "vx": _m(e.velocity[0]), "vy": _m(e.velocity[1]),
            "sigma": _m(e.position_sigma), "lost_for": round(e.lost_for, 3), "cov": cov,
        }
    doc["detections"] = [
        {"t": round(d.t, 3), "x": _m(d.x), "y": _m(d.y), "sigma": _m(d.sigma),
         "source": d.source, "accepted": u.accepted, "reason": u.reason}
        for d, u in detections
    ]
    paths: dict[str, list[list[float | None]]] = {}
    g = plan.guidance
    if g is not None and g.paths.size and len(vehicles) == g.paths.shape[0]:
        for sysid, path in zip(vehicles, g.paths, strict=True):
            paths[str(sysid)] = [[_m(p[0]), _m(p[1]), _m(p[2])] for p in path]
    doc["paths"] = paths
    doc["predicted_visibility"] = (round(g.predicted_visibility, _P)
                                   if g is not None and math.isfinite(g.predicted_visibility)
                                   else None)
    pm = plan.prediction
    if pm is None:
        doc["prediction"] = None
    else:
        steps = []
        for m in range(pm.horizon):
            keep = (pm.cells[m] >= 0) & (pm.prob[m] >= min_probability)
            xy, p = pm.cell_xy[m][keep], pm.prob[m][keep]
            steps.append([[_m(x), _m(y), round(float(q), _P)] for (x, y), q in zip(xy, p,
                                                                                   strict=True)])
        doc["prediction"] = {"level": pm.level, "dt": dt, "cell_size": cell_size,
                             "steps": steps}
    return doc


def step_seen(view: dict[str, Any]) -> bool:
    """Whether a camera reported the target in the step of ``view``: its detections, fused
    or not (the paper's visibility is a camera's sighting, not the track filter's verdict).
    The measured visibility of the console and of ``persense replay`` alike."""
    return bool(view.get("detections"))
