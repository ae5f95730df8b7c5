"""Planner modes: the strategy that turns a probability map into heading-rate commands.

Each mode is a class behind :class:`PlannerMode`. It owns its state between steps (the
paper's last Eq. 49 choice; the cooperative planner's last sequences and its own
longer-horizon predictor) and reads its own section of the configuration (``guidance`` for
the paper; ``guidance.cooperative`` and ``prediction.cooperative`` for the cooperative
mode). :class:`planner.session.PlannerSession` holds one instance per mode it has run and
calls whichever the configuration names; a third mode is a third class in :data:`MODES`
(and its name in :data:`planner.config.PLANNERS`, which the configuration is checked
against).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from .citymap import CityMap
from .config import PlannerConfig
from .cooperative import plan_cooperative
from .guidance import GuidanceResult, plan_guidance
from .kinematics import UavState
from .prediction import Predictor, ProbabilityMap
from .visibility import VisibilityModel

__all__ = ["MODES", "CooperativePlanner", "PaperPlanner", "PlannerMode"]


class PlannerMode(Protocol):
    """One planner mode, with its state between steps."""

    def predictor(self, base: Predictor, config: PlannerConfig) -> Predictor:
        """The predictor whose probability map this mode plans on (``base``: the session's,
        over the paper's horizon k*)."""
        ...

    def plan(self, uavs: Sequence[UavState], prediction: ProbabilityMap,
             visibility: VisibilityModel, config: PlannerConfig) -> GuidanceResult:
        """Choose this step's commands for ``uavs`` (in their order) and remember what the
        next step starts from."""
        ...


class PaperPlanner:
    """Π2 of the paper (Eq. 47-54, section 5.2) over the session's probability map; the
    coordinate descent of more than ``guidance.exhaustive_max_uavs`` UAVs starts from the
    last step's choice."""

    def __init__(self, city: CityMap) -> None:
        del city  # the paper's planner needs no map of its own
        self._previous_choice: list[int] | None = None

    def predictor(self, base: Predictor, config: PlannerConfig) -> Predictor:
        return base

    def plan(self, uavs: Sequence[UavState], prediction: ProbabilityMap,
             visibility: VisibilityModel, config: PlannerConfig) -> GuidanceResult:
        result = plan_guidance(uavs, prediction, visibility, uav=config.uav,
                               params=config.guidance, dt=config.dt,
                               previous=self._previous_choice)
        self._previous_choice = [int(c) for c in result.choice]
        return result


class CooperativePlanner:
    """The joint-visibility planner (planner.cooperative, docs/cooperative.md): its own
    predictor over ``guidance.cooperative.horizon`` with ``prediction.cooperative``'s
    refinements, warm-started from each UAV's last sequence (by ``uav_id``)."""

    def __init__(self, city: CityMap) -> None:
        self._city = city
        self._predictor: Predictor | None = None
        self._previous: dict[int, np.ndarray] = {}

    def predictor(self, base: Predictor, config: PlannerConfig) -> Predictor:
        refinements = config.prediction.cooperative
        params = dataclasses.replace(base.params, horizon=config.guidance.cooperative.horizon)
        own = self._predictor
        if own is None or own.params != params or own.cooperative != refinements:
            own = self._predictor = Predictor(self._city, params=params, target=base.target,
                                              dt=base.dt, cooperative=refinements)
        return own

    def plan(self, uavs: Sequence[UavState], prediction: ProbabilityMap,
             visibility: VisibilityModel, config: PlannerConfig) -> GuidanceResult:
        plan = plan_cooperative(uavs, prediction, visibility, uav=config.uav,
                                params=config.guidance, dt=config.dt, previous=self._previous)
        self._previous = {u.uav_id: plan.fractions[i] for i, u in enumerate(uavs)}
        return plan.guidance


MODES: dict[str, Callable[[CityMap], PlannerMode]] = {
    "paper": PaperPlanner,
    "cooperative": CooperativePlanner,
}
"""Every planner mode by its configuration name (``guidance.planner``)."""
