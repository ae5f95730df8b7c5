"""Median VisibilityModel.visible_pairs() time on the Table 1 city, and the per-ray reference.

Targets are road-cell centres; UAVs fly at the Table 1 altitude (100 m). Two workloads:
``map``, UAVs anywhere over the map (many pairs beyond R_C, which cost only the range test),
and ``in range``, UAVs within R_C of their target as the guidance layer sees them. R_C is the
configuration's default. A benchmark, not a test: run it on a quiet machine.

    .venv/bin/python benchmarks/visibility_bench.py [--pairs 10000 100000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from planner.config import SensorParams
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.visibility import VisibilityModel, line_of_sight_reference

ALTITUDE = 100.0  # m, Table 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--reference-pairs", type=int, default=2_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(7))
    r_c = SensorParams().range
    t0 = time.perf_counter()
    model = VisibilityModel.for_map(city, sensor_range=r_c)
    build_ms = (time.perf_counter() - t0) * 1e3
    rng = np.random.default_rng(args.seed)
    road = city.cells.centres[city.cells.road_cells]
    xmin, ymin, xmax, ymax = city.extent
    reach = math.sqrt(r_c**2 - ALTITUDE**2)  # horizontal distance at which |r| = R_C

    def workload(kind: str, n: int) -> tuple[np.ndarray, np.ndarray]:
        target = road[rng.integers(len(road), size=n)]
        if kind == "map":
            uav_xy = np.c_[rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)]
        else:
            bearing = rng.uniform(0.0, 2.0 * math.pi, n)
            dist = reach * np.sqrt(rng.random(n)) * (1.0 - 1e-9)
            uav_xy = target + dist[:, None] * np.c_[np.sin(bearing), np.cos(bearing)]
        return np.c_[uav_xy, np.full(n, ALTITUDE)], target

    print(f"VisibilityModel.visible_pairs, Table 1 city ({len(city.buildings)} buildings), "
          f"R_C {r_c:g} m, UAVs at {ALTITUDE:g} m (construction {build_ms:.1f} ms)")
    for kind in ("map", "in range"):
        for n in args.pairs:
            uav, target = workload(kind, n)
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                seen = model.visible_pairs(uav, target)
                times.append(time.perf_counter() - t0)
            ms = np.array(times) * 1e3
            print(f"  {kind:8s} {n:>7d} pairs  median {np.median(ms):7.2f} ms  "
                  f"({np.median(ms) * 1e3 / n:5.2f} µs/pair, {seen.mean():4.0%} visible)")

    uav, target = workload("in range", args.reference_pairs)
    t0 = time.perf_counter()
    for u, t in zip(uav, target, strict=True):
        line_of_sight_reference(city, u, t)
    per_pair_us = (time.perf_counter() - t0) / args.reference_pairs * 1e6
    print(f"  line_of_sight_reference, in range: {per_pair_us:.0f} µs/pair "
          f"({args.reference_pairs} pairs)")


if __name__ == "__main__":
    main()
