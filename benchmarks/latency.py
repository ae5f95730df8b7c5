"""Step latency of the daemon: telemetry or detection in -> setpoint out.

Runs the lockstep MAVLink closed loop (``persense sim`` + ``persense gcs`` processes, the
demo's scenario) and prints the median and p99 latency the daemon measured with its own
clock (from the input that completed a step to the last setpoint of that step leaving),
plus the run's wall time and visibility.

    .venv/bin/python benchmarks/latency.py [--duration 300] [--seed 1]
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path

from sim_bridge.closed_loop_run import ClosedLoopSpec, run_closed_loop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--uavs", type=int, default=2)
    args = parser.parse_args()
    spec = ClosedLoopSpec(seed=args.seed, duration=args.duration, n_uavs=args.uavs)
    with tempfile.TemporaryDirectory() as tmp:
        result = asyncio.run(run_closed_loop(spec, Path(tmp)))
    latency = result.final_status["latency_ms"]
    print(f"steps {result.steps}, samples {latency['samples']}")
    print(f"step latency: median {latency['median']:.2f} ms, p99 {latency['p99']:.2f} ms")
    print(f"wall {result.wall_s:.1f} s for {args.duration:g} s simulated; "
          f"visibility {result.visibility:.3f}")


if __name__ == "__main__":
    main()
