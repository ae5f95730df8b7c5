"""The behavioural patterns of paper section 4.1.2 and their accuracies A_i (Eq. 32-38).

Shared by the pattern recogniser (which measures the accuracies) and the prediction (which
refines its turn PMFs with them, Eq. 30-32).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BEHAVIOURS", "PATTERNS", "PatternAccuracies"]

PATTERNS = ("traffic_rules", "shortest_path", "decelerating", "high_turn_ratio")
BEHAVIOURS: tuple[str, ...] = ("random", "traffic_rules", "shortest_path", "high_turn_ratio",
                               "decelerating")
"""The target behaviour sets of paper section 6 (Table 2's rows): a random target and one
per pattern, in the campaign's fixed order (its seeds use the index)."""


@dataclass(frozen=True, kw_only=True)
class PatternAccuracies:
    """A_i of Eq. 32, each in [0, 1]; 0 means not recognised / no effect.

    Attributes:
        traffic_rules: Eq. 33.
        shortest_path: Eq. 35.
        decelerating: Eq. 36.
        high_turn_ratio: Eq. 38.
        slowing_down: the target is decelerating now (for the decelerating pattern's
            allowed set).
        origin_node: node index of p_T(0) for the shortest-path pattern (Eq. 34), or None.
    """

    traffic_rules: float = 0.0
    shortest_path: float = 0.0
    decelerating: float = 0.0
    high_turn_ratio: float = 0.0
    slowing_down: bool = False
    origin_node: int | None = None
