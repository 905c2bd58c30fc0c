"""The messaging overhead: the distributed step time beside the in-process one, same scenario.

    python benchmarks/bench_distributed.py [--scenario rotterdam] [--config constant]

Runs the scenario in one process (``cfot simulate``'s loop) and as separate processes
over Zenoh on loopback (``cfot run``, lockstep), and prints the negotiation's wall time
per step in both (median, p99; measured by the coordinator from the step's opening to
its ObjectCommand) and the ratio of the medians. Target: at most 1.5.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from cfot.transport import build, config_from_scenario, run
from plant.scenario import load_scenario


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--config", default="constant", choices=("constant", "towline"))
    args = p.parse_args()
    local = run(build(config_from_scenario(load_scenario(args.scenario), configuration=args.config)))["step_seconds"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        subprocess.run(
            [sys.executable, "-m", "cfot.cli", "run", "--scenario", args.scenario, "--config", args.config, "--out", str(out), "--no-figures", "--run", "bench"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        remote = np.load(out / "results.npz")["step_seconds"]
    print(f"{args.scenario}, {args.config} configuration, {len(local)} steps in one process, {len(remote)} distributed")
    print(f"  in one process   median {1e3 * np.median(local):7.2f} ms   p99 {1e3 * np.percentile(local, 99):7.2f} ms")
    print(f"  distributed      median {1e3 * np.median(remote):7.2f} ms   p99 {1e3 * np.percentile(remote, 99):7.2f} ms")
    print(f"  ratio of medians {np.median(remote) / np.median(local):.2f} (target <= 1.5)")


if __name__ == "__main__":
    main()
