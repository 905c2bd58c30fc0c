"""Per-step negotiation time of the one-process system, split by where it goes.

    python benchmarks/bench_negotiation.py [--scenario rotterdam] [--config constant towline]

Runs the scenario to the end in each configuration and prints, per step: the median,
p90 and p99 of the negotiation's wall time, the share spent in the ASVs' QPs (build and
solve), the object's QP (build and solve) and the allocation, and the distribution of
ADMM iterations. Timing wrappers are put around the controllers' methods from outside:
the controllers themselves never read a clock.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from cfot.config import CONFIGURATIONS, config_from_scenario
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, run


def timed(bucket: dict, name: str, fn):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            bucket[name] += time.perf_counter() - start

    return wrapper


def bench(scenario_name: str, configuration: str) -> None:
    scenario = load_scenario(scenario_name)
    sim = build(config_from_scenario(scenario, configuration=configuration))
    per_step: list[dict] = []
    bucket: dict = defaultdict(float)
    for asv in sim.asvs:
        asv.begin = timed(bucket, "asv", asv.begin)
        asv.respond = timed(bucket, "asv", asv.respond)
    ctrl = sim.coordinator.controller
    ctrl.prepare = timed(bucket, "object", ctrl.prepare)
    ctrl.solve = timed(bucket, "object", ctrl.solve)
    alloc = sim.coordinator.allocation
    alloc.allocate = timed(bucket, "allocation", alloc.allocate)

    def progress(_done) -> None:
        per_step.append(dict(bucket))
        bucket.clear()

    results = run(sim, progress)
    steps = 1e3 * results["step_seconds"]
    parts = {name: 1e3 * np.array([s.get(name, 0.0) for s in per_step]) for name in ("asv", "object", "allocation")}
    iters = results["admm_iterations"]
    print(f"\n{scenario_name}, {configuration} configuration: {len(steps)} steps, reached goal: {bool(results['reached_goal'])}")
    print(f"  step [ms]       median {np.median(steps):7.2f}   p90 {np.percentile(steps, 90):7.2f}   p99 {np.percentile(steps, 99):7.2f}")
    total = steps.sum()
    for name, values in parts.items():
        print(
            f"  {name:<14} median {np.median(values):7.2f}   p90 {np.percentile(values, 90):7.2f}   "
            f"p99 {np.percentile(values, 99):7.2f}   share {100 * values.sum() / total:5.1f} %"
        )
    other = steps - sum(parts.values())
    print(f"  {'glue':<14} median {np.median(other):7.2f}   share {100 * other.sum() / total:5.1f} %")
    per_iter = steps / np.maximum(iters, 1)
    print(f"  per iteration  median {np.median(per_iter):7.2f} ms")
    values, counts = np.unique(iters, return_counts=True)
    print("  ADMM iterations: median %.0f; " % np.median(iters) + ", ".join(f"{v}: {c}" for v, c in zip(values, counts)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--config", nargs="+", default=["constant", "towline"], choices=CONFIGURATIONS)
    args = p.parse_args()
    for configuration in args.config:
        bench(args.scenario, configuration)


if __name__ == "__main__":
    main()
