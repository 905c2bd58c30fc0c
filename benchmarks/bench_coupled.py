"""The coupled plant's cost: Rotterdam in one process (``cfot simulate``'s run), ideal and
coupled, each configuration; prints the whole run's wall time, the plant's share of it,
the median plant step and the integrator's right-hand sides per sample.

    .venv/bin/python benchmarks/bench_coupled.py [--config towline] [--rounds 1]

The target of issue 14: the coupled run within 60 s in one process (about 525 s with the
former RK4 plant of 200 sub-steps per sample).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cfot.config import load_config
from cfot.simulation import build, run


def timed_run(configuration: str, plant: str) -> dict[str, float]:
    sim = build(load_config("rotterdam", configuration, plant))
    step, seconds = sim.plant.step, []

    def timed(*args):
        start = time.perf_counter()
        out = step(*args)
        seconds.append(time.perf_counter() - start)
        return out

    sim.plant.step = timed
    start = time.perf_counter()
    results = run(sim)
    wall = time.perf_counter() - start
    evaluations = getattr(sim.plant, "evaluations", 0) / max(len(seconds), 1)
    goal = np.hypot(*(results["object_state"][-1, :2] - sim.config.scenario.waypoints_array()[-1]))
    return {"wall": wall, "plant": float(np.sum(seconds)), "median_ms": 1e3 * float(np.median(seconds)), "rhs": evaluations, "steps": len(seconds), "goal": goal}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=("constant", "towline"), action="append")
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    for configuration in args.config or ["towline"]:
        for plant in ("ideal", "coupled"):
            rows = [timed_run(configuration, plant) for _ in range(args.rounds)]
            med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
            print(
                f"{configuration:8s} {plant:7s} run {med['wall']:6.1f} s  plant {med['plant']:6.1f} s ({100 * med['plant'] / med['wall']:3.0f} %)  "
                f"step {med['median_ms']:6.2f} ms  rhs/sample {med['rhs']:5.0f}  steps {med['steps']:.0f}  goal {med['goal']:.3f} m"
            )


if __name__ == "__main__":
    main()
