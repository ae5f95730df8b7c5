"""The seed-stream layout of one scenario: which child of its seed sequence feeds what.

Every program that flies scenario ``seed`` (the in-process loop, ``persense sim``, the daemon's
evaluation mode, the campaign) draws from the same children, so that the same seed gives the
same target, UAV starts, noise and planner draws everywhere (common random numbers across the
campaign's levels and planners, bit-identical closed loops). The children are made from the
sequence's entropy and spawn key, so reading them never consumes the sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ScenarioStreams"]


@dataclass(frozen=True)
class ScenarioStreams:
    """The children of a scenario's seed sequence, by use (child index in brackets).

    Attributes:
        target: [0] the target simulator's drive.
        uavs: [1] the UAVs' initial states.
        noise: [2] the detection noise.
        planner: [3] the planner session's generator.
        record: [4] the initial behavioural record (paper section 6).
        sixth: [5] the campaign's generated city (``map.manhattan``) and ``persense sim``'s
            camera altitude and velocity noise. The two never meet: the simulator flies a
            map it is given, and the campaign has no camera model.
    """

    target: np.random.SeedSequence
    uavs: np.random.SeedSequence
    noise: np.random.SeedSequence
    planner: np.random.SeedSequence
    record: np.random.SeedSequence
    sixth: np.random.SeedSequence

    @classmethod
    def of(cls, seed: int | np.random.SeedSequence) -> ScenarioStreams:
        """The streams of ``seed`` (an int, or a sequence, which is left unconsumed): child
        i equals ``SeedSequence(...).spawn(6)[i]`` of a fresh sequence."""
        base = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        children = [np.random.SeedSequence(base.entropy, spawn_key=(*base.spawn_key, i),
                                           pool_size=base.pool_size) for i in range(6)]
        return cls(*children)
