"""A lossy network on every link: does the run ride it out? One `cfot run` per seed.

    python benchmarks/bench_lossy.py [--drop 0.2] [--delay 0] [--seeds 1 2 3 4 5] [--deadline 0.05] [--jobs 1]

Each seed is a whole `cfot run` (Rotterdam, constant configuration, lockstep, the given
message faults on every link) in a directory of its own; the script prints one line per
seed and the figures that say whether the run was ridden out: it completed, the object's
final distance to the goal (target: within 0.5 m), every clearance's margin over its
safety distance (target: all >= 0), the hull gap (target: > 0), the worst formation error, the ADMM
iterations (median, p90), the reused predictions, the messages dropped, and the wall
time. Exit code 1 if any seed misses a target.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

CLEARANCES = (("object_static", "object"), ("asv_static", "asv"), ("object_moving", "object"), ("asv_moving", "asv"))


def one(seed: int, args: argparse.Namespace, root: Path) -> dict:
    out = root / f"seed{seed}"
    argv = [
        sys.executable, "-m", "cfot.cli", "run", "--out", str(out), "--no-figures", "--quiet", "--run", f"lossy{seed}",
        "--scenario", args.scenario, "--deadline", repr(args.deadline), "--drop", repr(args.drop),
        "--delay", repr(args.delay), "--seed", str(seed),
    ]  # fmt: skip
    started = time.monotonic()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=args.timeout)
    wall = time.monotonic() - started
    summary_file = out / "summary.json"
    if not summary_file.exists():
        return {"seed": seed, "code": done.returncode, "wall": wall, "error": done.stderr.strip().splitlines()[-1:] or ["no summary"]}
    s = json.loads(summary_file.read_text())
    margins = {
        key: (s["clearance_m"][key] - s["safety_distance_m"][who]) if s["clearance_m"].get(key) is not None else None
        for key, who in CLEARANCES
    }
    margins["asv_separation"] = s["asv_separation_min_m"] - s["safety_distance_m"]["asv"]
    return {
        "seed": seed, "code": done.returncode, "wall": wall, "complete": s["complete"], "steps": s["steps"],
        "final": s["final_distance_to_goal_m"], "margins": margins, "hull_gap": s["hull_gap_min_m"],
        "formation": s["formation_error_m"]["max"], "iterations": s["admm_iterations"],
        "reused": s["reused_predictions"], "dropped": s.get("link", {}).get("injected", {}).get("drop", 0),
        "violations": s["violations"],
    }  # fmt: skip


def held(row: dict) -> bool:
    """The targets: completed, within 0.5 m of the goal, every clearance held (no hull touching another)."""
    if "error" in row:
        return False
    return row["complete"] and row["final"] <= 0.5 and all(m is None or m >= 0 for m in row["margins"].values()) and row["hull_gap"] > 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="rotterdam")
    p.add_argument("--drop", type=float, default=0.2, help="probability that a sample is lost, on every link")
    p.add_argument("--delay", type=float, default=0.0, help="s every sample is held, on every link")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--deadline", type=float, default=0.05, help="s a lockstep wait lasts before a message counts as lost")
    p.add_argument("--jobs", type=int, default=1, help="runs at once (each is five processes)")
    p.add_argument("--timeout", type=float, default=1800.0, help="s a run may take")
    p.add_argument("--out", help="keep the runs here (default: a temporary directory)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        print(f"{args.scenario}, constant, lockstep, --drop {args.drop} --delay {args.delay} --deadline {args.deadline} on every link")
        with ThreadPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(lambda seed: one(seed, args, root), args.seeds))
    print(f"{'seed':>4} {'ok':>3} {'steps':>5} {'goal m':>7} {'worst clearance margin m':>26} {'hull gap':>8} {'form. m':>7} "
          f"{'iter med/p90':>12} {'reused':>6} {'dropped':>7} {'wall s':>7}  violations")  # fmt: skip
    for row in rows:
        if "error" in row:
            print(f"{row['seed']:>4}  no  exit {row['code']} after {row['wall']:.0f} s: {row['error'][0]}")
            continue
        name, worst = min(((k, v) for k, v in row["margins"].items() if v is not None), key=lambda kv: kv[1])
        it = row["iterations"]
        print(f"{row['seed']:>4} {'yes' if held(row) else 'no':>3} {row['steps']:>5} {row['final']:>7.3f} {worst:>+9.3f} ({name:>14}) "
              f"{row['hull_gap']:>8.3f} {row['formation']:>7.3f} {it['median']:>5.0f}/{it['p90']:<6.0f} {row['reused']:>6} "
              f"{row['dropped']:>7} {row['wall']:>7.0f}  {', '.join(row['violations']) or '-'}")  # fmt: skip
    ok = sum(held(row) for row in rows)
    print(f"{ok} of {len(rows)} seeds completed within 0.5 m of the goal with every clearance held")
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
