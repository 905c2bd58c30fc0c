"""The cost of secure mode: a plain and a secure distributed run, alternated, same scenario.

    python benchmarks/bench_secure.py [--scenario rotterdam] [--config constant] [--rounds 3] [--router]

Issues a fresh set of certificates (``cfot certs``) into a temporary directory, then
runs the processes ``cfot run`` starts (lockstep, peer to peer on loopback, or around a
router with ``--router``) plain and with ``--secure DIR``, one after the other
``--rounds`` times, so that both see the same phases of a shared host's load. Prints
each round's median step times (the negotiation's wall time per step, measured by the
coordinator), the medians over every round of each mode and their ratio (target: at
most 1.2), and whether the secure runs' trajectories are the plain runs'.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from cfot.certs import CertificateSettings, issue
from cfot.config import CONFIGURATIONS, ProcessOptions, config_from_scenario
from cfot.launch import launch
from cfot.plant.scenario import load_scenario
from cfot.world import tow_geometry

RUN = "bench-secure"
TARGET = 1.2  # the secure run's median step time, at most this many times the plain run's


def one_run(options: ProcessOptions, n_asv: int, router: bool, secure: str | None) -> dict[str, np.ndarray]:
    """A distributed run to its end; its results (the plant's results.npz)."""
    outcome = launch(options, n_asv, router=router, log_dir=Path(options.out) / "logs", secure=secure)
    if outcome.stopped or outcome.plant_code not in (0, 3):
        raise SystemExit(f"a {'secure' if secure else 'plain'} run ended badly: {outcome}")
    return dict(np.load(Path(options.out) / "results.npz"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--config", default="constant", choices=CONFIGURATIONS)
    p.add_argument("--rounds", type=int, default=3, help="plain and secure runs, alternated (default 3)")
    p.add_argument("--router", action="store_true", help="every participant a client of a router process")
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds must be at least 1, got {args.rounds}")
    n_asv = tow_geometry(config_from_scenario(load_scenario(args.scenario), configuration=args.config)).n_asv
    steps: dict[str, list[np.ndarray]] = {"plain": [], "secure": []}
    deviation = 0.0  # m, the largest difference between a secure and a plain run's positions
    with tempfile.TemporaryDirectory() as tmp:
        certificates = Path(tmp) / "certs"
        issue(certificates, CertificateSettings(agents=n_asv))
        for r in range(args.rounds):
            results = {}
            for mode in ("plain", "secure"):
                options = ProcessOptions(run=RUN, scenario=args.scenario, configuration=args.config, out=str(Path(tmp) / f"{mode}{r}"))
                results[mode] = one_run(options, n_asv, args.router, str(certificates) if mode == "secure" else None)
                steps[mode].append(results[mode]["step_seconds"])
            for key in ("object_state", "asv_state"):
                a, b = results["plain"][key], results["secure"][key]
                deviation = max(deviation, np.inf if a.shape != b.shape else float(np.max(np.abs(a[..., :2] - b[..., :2]))))
            plain, secure = (np.median(steps[m][-1]) for m in ("plain", "secure"))
            print(f"round {r + 1}: plain {1e3 * plain:.2f} ms, secure {1e3 * secure:.2f} ms, ratio {secure / plain:.2f}", flush=True)
    plain, secure = np.concatenate(steps["plain"]), np.concatenate(steps["secure"])
    topology = "around a router" if args.router else "peer to peer"
    print(f"{args.scenario}, {args.config} configuration, {topology}, {args.rounds} rounds: {len(plain)} steps plain, {len(secure)} secure")
    print(f"  plain    median {1e3 * np.median(plain):7.2f} ms   p99 {1e3 * np.percentile(plain, 99):7.2f} ms")
    print(f"  secure   median {1e3 * np.median(secure):7.2f} ms   p99 {1e3 * np.percentile(secure, 99):7.2f} ms")
    print(f"  ratio of medians {np.median(secure) / np.median(plain):.2f} (target <= {TARGET})")
    print(f"  largest difference of a position between the secure and the plain runs: {deviation:.3g} m")


if __name__ == "__main__":
    main()
