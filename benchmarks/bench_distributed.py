"""The messaging overhead: the distributed step time beside the in-process one, same scenario.

    python benchmarks/bench_distributed.py [--scenario rotterdam] [--config constant] [--rounds 3]

Runs the scenario in one process (``cfot simulate``'s loop) and as separate processes
over Zenoh on loopback (the processes ``cfot run`` starts, lockstep), one after the other
``--rounds`` times, so that both see the same phases of a shared host's load, and prints
each round's medians, then the negotiation's wall time per step over every round in both
(median, p99; measured by the coordinator from the step's opening to its ObjectCommand)
and the ratio of the medians (target: at most 1.5). On Linux it also prints the CPU time each participant spends per step in steady
state (from /proc, between the 40th step and the 40th before the last), beside the
CPU per step of the one-process run: where the overhead goes.
"""

from __future__ import annotations

import argparse
import bisect
import os
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from cfot.config import CONFIGURATIONS, ProcessOptions, config_from_scenario
from cfot.launch import Child, commands, stop
from cfot.plant.scenario import load_scenario
from cfot.protocol.keys import plant_state_key
from cfot.protocol.loopback import client_config, open_when_listening
from cfot.simulation import build, run

RUN = "bench"
SAMPLE_PERIOD = 0.2  # s between two readings of the participants' CPU times
MARGIN = 40  # steps left out at each end (start-up, the last steps)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid``, or None where /proc cannot tell."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def distributed(options: ProcessOptions, n_asv: int) -> tuple[np.ndarray, dict[str, float] | None]:
    """Run the participants; return the coordinator's step times and each one's CPU per step."""
    argv = commands(options, n_asv)
    # A client of the plant alone, to time the steps: it adds no peer to the participants' mesh.
    config = client_config(argv["plant"][argv["plant"].index("--listen") + 1])
    states: list[float] = []  # wall time of each PlantState seen
    samples: list[tuple[float, dict[str, float | None]]] = []
    children: list[Child] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(SAMPLE_PERIOD):
            samples.append((time.time(), {c.name: cpu_seconds(c.process.pid) for c in children}))

    try:
        for name, a in argv.items():
            children.append(Child(name, subprocess.Popen(a, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)))
        threading.Thread(target=sample, daemon=True).start()
        with open_when_listening(config) as session:
            listener = session.declare_subscriber(plant_state_key(options.run), lambda _: states.append(time.time()))
            plant = next(c for c in children if c.name == "plant")
            if plant.process.wait() != 0:
                raise SystemExit(f"the plant exited with code {plant.process.returncode}")
            listener.undeclare()
    finally:
        done.set()
        stop(children)
    steps = np.load(Path(options.out) / "results.npz")["step_seconds"]
    return steps, _cpu_per_step(states, samples)


def _cpu_per_step(states: list[float], samples: list) -> dict[str, float] | None:
    if len(states) < 3 * MARGIN or len(samples) < 2:
        return None
    first = min(samples, key=lambda s: abs(s[0] - states[MARGIN]))
    last = min(samples, key=lambda s: abs(s[0] - states[-MARGIN]))
    count = bisect.bisect(states, last[0]) - bisect.bisect(states, first[0])
    if count <= 0 or any(v is None for v in (*first[1].values(), *last[1].values())):
        return None
    return {name: (last[1][name] - first[1][name]) / count for name in first[1]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--config", default="constant", choices=CONFIGURATIONS)
    p.add_argument("--rounds", type=int, default=3, help="one-process and distributed runs, alternated (default 3)")
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds must be at least 1, got {args.rounds}")
    config = config_from_scenario(load_scenario(args.scenario), configuration=args.config)
    local, remote, local_cpu, remote_cpu = [], [], [], []
    for r in range(args.rounds):
        sim = build(config)
        cpu = time.process_time()
        steps = run(sim)["step_seconds"]
        local_cpu.append((time.process_time() - cpu) / len(steps))
        local.append(steps)
        with tempfile.TemporaryDirectory() as tmp:
            options = ProcessOptions(run=RUN, scenario=args.scenario, configuration=args.config, out=str(Path(tmp) / "run"))
            steps, cpu_per_step = distributed(options, sim.geometry.n_asv)
        remote.append(steps)
        remote_cpu.append(cpu_per_step)
        print(f"round {r + 1}: one process {1e3 * np.median(local[-1]):.2f} ms, distributed {1e3 * np.median(steps):.2f} ms, "
              f"ratio {np.median(steps) / np.median(local[-1]):.2f}", flush=True)
    local, remote = np.concatenate(local), np.concatenate(remote)
    print(f"{args.scenario}, {args.config} configuration, {args.rounds} rounds: {len(local)} steps in one process, {len(remote)} distributed")
    print(f"  in one process   median {1e3 * np.median(local):7.2f} ms   p99 {1e3 * np.percentile(local, 99):7.2f} ms")
    print(f"  distributed      median {1e3 * np.median(remote):7.2f} ms   p99 {1e3 * np.percentile(remote, 99):7.2f} ms")
    print(f"  ratio of medians {np.median(remote) / np.median(local):.2f} (target <= 1.5)")
    print(f"CPU per step (mean over rounds): in one process {1e3 * np.mean(local_cpu):.2f} ms (plant included)")
    measured = [c for c in remote_cpu if c is not None]
    if not measured:
        print("  distributed: not measured (needs /proc and a run of more than 120 steps)")
        return
    names = list(measured[0])
    for name in names:
        print(f"  {name:12s} {1e3 * np.mean([c[name] for c in measured]):6.2f} ms")
    print(f"  {'all':12s} {1e3 * np.mean([sum(c.values()) for c in measured]):6.2f} ms")


if __name__ == "__main__":
    main()
