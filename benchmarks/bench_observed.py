"""The cost of watching a run: a plain distributed run and one with a monitor and a recorder attached, alternated.

    python benchmarks/bench_observed.py [--scenario rotterdam] [--config constant] [--rounds 3] [--router]

Runs the processes ``cfot run`` starts (lockstep, peer to peer on loopback, or around a
router with ``--router``) as they are, and with the run made joinable (``--listen``, the
door), recorded by the launcher (``--record FILE.mcap``) and watched by a ``cfot monitor
--json`` process attached through the door, one after the other ``--rounds`` times so
that both see the same phases of a shared host's load. Prints each round's median step
time (the negotiation's wall time per step, measured by the coordinator), the medians
over every round of each mode and their ratio (target: at most 1.1), the messages
recorded against those the participants sent, and whether the trajectories are equal.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from cfot.config import CONFIGURATIONS, ProcessOptions, config_from_scenario
from cfot.door import RecordTarget
from cfot.launch import free_ports, launch
from cfot.plant.scenario import load_scenario
from cfot.recording import settings_of
from cfot.world import tow_geometry

RUN = "bench-observed"
TARGET = 1.1  # the observed run's median step time, at most this many times the plain run's


def one_run(options: ProcessOptions, n_asv: int, router: bool, observed: bool, config, tmp: Path) -> tuple[dict[str, np.ndarray], int, int]:
    """A distributed run to its end: its results, the messages its participants sent and those recorded."""
    monitor = None
    listen, record = (), None
    if observed:
        endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
        listen = (endpoint,)
        path = Path(options.out + ".mcap")
        settings = settings_of(config, {"run": options.run, "configuration": options.configuration, "plant": options.plant, "clock": options.clock})
        record = RecordTarget(path, Path(config.scenario.source).read_text(), settings)
        monitor = subprocess.Popen([sys.executable, "-m", "cfot.cli", "monitor", "--connect", endpoint, "--run", options.run, "--json", "--duration", "600"],
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    before_self, before_children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        outcome = launch(options, n_asv, router=router, log_dir=Path(options.out) / "logs", listen=listen, record=record)
        after_run = resource.getrusage(resource.RUSAGE_CHILDREN)
        after_self = resource.getrusage(resource.RUSAGE_SELF)
        if monitor is not None:
            seen = json.loads(monitor.communicate(timeout=60)[0])
            if not seen["ended"]:
                raise SystemExit("the monitor did not see the run end")
        after_monitor = resource.getrusage(resource.RUSAGE_CHILDREN)
    finally:
        if monitor is not None and monitor.poll() is None:
            monitor.kill()
    if outcome.stopped or outcome.plant_code not in (0, 3):
        raise SystemExit(f"a run ended badly: {outcome}")
    sent = sum(p["count"] for f in (Path(options.out) / "logs").glob("*.link.json") for p in json.loads(f.read_text())["published"].values())
    recorded = 0
    if record is not None:
        from cfot.recording import MESSAGE_ENCODING, open_recording

        recorded = sum(1 for e in open_recording(record.path).entries if e.encoding == MESSAGE_ENCODING)
    cpu = lambda a, b: (a.ru_utime + a.ru_stime) - (b.ru_utime + b.ru_stime)  # noqa: E731
    # CPU s: the participants (and router), the launcher (with the door and the recorder), the monitor
    seconds = (cpu(after_run, before_children), cpu(after_self, before_self), cpu(after_monitor, after_run))
    return dict(np.load(Path(options.out) / "results.npz")), sent, recorded, seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--config", default="constant", choices=CONFIGURATIONS)
    p.add_argument("--rounds", type=int, default=3, help="plain and observed runs, alternated (default 3)")
    p.add_argument("--router", action="store_true", help="every participant a client of a router process (the door)")
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds must be at least 1, got {args.rounds}")
    config = config_from_scenario(load_scenario(args.scenario), configuration=args.config)
    n_asv = tow_geometry(config).n_asv
    steps: dict[str, list[np.ndarray]] = {"plain": [], "observed": []}
    deviation = 0.0
    cpu: dict[str, list[np.ndarray]] = {"plain": [], "observed": []}  # CPU s per step: participants, launcher, monitor
    sent_total = recorded_total = 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            results = {}
            for mode in ("plain", "observed"):
                out = Path(tmp) / f"{mode}{r}"
                options = ProcessOptions(run=RUN, scenario=args.scenario, configuration=args.config, out=str(out), link_log=str(out / "logs"))
                results[mode], sent, recorded, seconds = one_run(options, n_asv, args.router, mode == "observed", config, Path(tmp))
                cpu[mode].append(np.array(seconds) / len(results[mode]["step_seconds"]))
                steps[mode].append(results[mode]["step_seconds"])
                if mode == "observed":
                    sent_total, recorded_total = sent_total + sent, recorded_total + recorded
            for key in ("object_state", "asv_state"):
                a, b = results["plain"][key], results["observed"][key]
                deviation = max(deviation, np.inf if a.shape != b.shape else float(np.max(np.abs(a - b))))
            plain, observed = (np.median(steps[m][-1]) for m in ("plain", "observed"))
            print(f"round {r + 1}: plain {1e3 * plain:.2f} ms, observed {1e3 * observed:.2f} ms, ratio {observed / plain:.2f}", flush=True)
    plain, observed = np.concatenate(steps["plain"]), np.concatenate(steps["observed"])
    topology = "around a router" if args.router else "peer to peer"
    print(f"{args.scenario}, {args.config} configuration, {topology}, {args.rounds} rounds: {len(plain)} steps plain, {len(observed)} observed")
    print(f"  plain     median {1e3 * np.median(plain):7.2f} ms   p99 {1e3 * np.percentile(plain, 99):7.2f} ms")
    print(f"  observed  median {1e3 * np.median(observed):7.2f} ms   p99 {1e3 * np.percentile(observed, 99):7.2f} ms   (a monitor and a recorder attached)")
    ratios = [np.median(o) / np.median(q) for o, q in zip(steps["observed"], steps["plain"])]
    print(f"  ratio of medians {np.median(observed) / np.median(plain):.2f} (target <= {TARGET}); the rounds' ratios {', '.join(f'{x:.2f}' for x in ratios)}, median {np.median(ratios):.2f}")
    for mode in ("plain", "observed"):
        run_cpu, launcher_cpu, monitor_cpu = 1e3 * np.median(cpu[mode], axis=0)
        print(f"  CPU per step, {mode:8s}: participants {run_cpu:.2f} ms, launcher (door, recorder) {launcher_cpu:.2f} ms, monitor {monitor_cpu:.2f} ms")
    print(f"  messages recorded {recorded_total} of {sent_total} sent; largest difference of a state between the runs: {deviation:.3g}")


if __name__ == "__main__":
    main()
