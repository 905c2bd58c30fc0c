"""``cfot study faults``: how the transport rides out a bad network, case by case.

Each run is a whole ``cfot run`` (its five processes, lockstep, constant configuration)
with message faults on every link, in a directory of its own; the cases are

- ``drop`` P: each sample lost with probability P, P in 0, 5, 10, 20, 30 %;
- ``delay`` D: each sample held D x Ts, D in 0.1 and 0.3 (0 is the drop-0 case);
- ``burst``: one agent (agent/2) silent for 3 steps, from ``burst_at`` s: every sample
  it sends is lost at every receiver (a faults file's window, ``burst.toml``).

A case whose faults draw nothing at random (no loss, a fixed delay, the burst) repeats
itself in lockstep whatever the seed, and is run once; the others once per seed. Per
run the study keeps the outcome, the object's final distance to the goal, each
clearance's margin over its safety distance (the worst of them), the hull gap, the
worst formation deviation, the ADMM iterations (median, p90), the predictions reused,
the messages dropped, the solver faults and the wall time. It writes ``faults.csv``
(a row per run), ``faults.md`` (a row per case: the worst over its seeds) and
``faults.png`` into ``out``, and runs ``jobs`` runs at once.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import matplotlib

matplotlib.use("Agg")  # no screen: figures are only written to files

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

CSV_NAME, TABLE_NAME, FIGURE_NAME = "faults.csv", "faults.md", "faults.png"
DROPS = (0.0, 0.05, 0.1, 0.2, 0.3)
DELAYS = (0.1, 0.3)  # x Ts
BURST_AGENT, BURST_STEPS = "agent/2", 3
CLEARANCES = (("object_static", "object"), ("asv_static", "asv"), ("object_moving", "object"), ("asv_moving", "asv"))
COLUMNS = (
    "case", "seed", "outcome", "complete", "steps", "final_m", "worst_margin_m", "worst_margin_of", "hull_gap_m",
    "formation_max_m", "iterations_median", "iterations_p90", "reused", "dropped", "solver_faults", "wall_s", "violations",
)  # fmt: skip


@dataclass(frozen=True)
class Case:
    """One network condition: its name, the flags of ``cfot run`` that make it, whether it draws at random."""

    name: str
    flags: tuple[str, ...]
    random: bool

    def seeds(self, seeds: tuple[int, ...]) -> tuple[int, ...]:
        return seeds if self.random else seeds[:1]


def cases(dt: float, burst_file: Path, burst_at: float) -> list[Case]:
    """Every case of the study, in the order of its table."""
    out = [Case(f"drop {p:.0%}", ("--drop", repr(p)), p > 0) for p in DROPS]
    out += [Case(f"delay {d:g} Ts", ("--delay", repr(d * dt)), False) for d in DELAYS]
    out.append(Case(f"burst: {BURST_AGENT} silent {BURST_STEPS} steps from {burst_at:g} s", ("--faults", str(burst_file)), False))
    return out


def write_burst(path: Path, at: float, dt: float) -> None:
    """The faults file of the burst: everything ``BURST_AGENT`` sends, lost at every receiver, for BURST_STEPS steps."""
    path.write_text(
        f"# cfot study faults: {BURST_AGENT} silent for {BURST_STEPS} steps\n"
        f'[[rule]]\nsender = "{BURST_AGENT}"\nfrom = {at!r}\nuntil = {at + BURST_STEPS * dt!r}\ndrop = 1.0\n'
    )


def run_one(case: Case, seed: int, out: Path, scenario: str, deadline: float, timeout: float) -> dict:
    """One ``cfot run`` of ``case``; its row (``error`` set if it wrote no summary)."""
    folder = out / "runs" / _slug(case.name) / f"seed{seed}"
    argv = [
        sys.executable, "-m", "cfot.cli", "run", "--out", str(folder), "--no-figures", "--quiet", "--run", f"fs-{_slug(case.name)}-{seed}",
        "--scenario", scenario, "--deadline", repr(deadline), "--seed", str(seed), *case.flags,
    ]  # fmt: skip
    started = time.monotonic()
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
        error = (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1]
    except subprocess.TimeoutExpired:
        error = f"did not end within {timeout:g} s"
    row = {"case": case.name, "seed": seed, "wall_s": time.monotonic() - started}
    summary_file = folder / "summary.json"
    if not summary_file.exists():
        return row | {"outcome": "error", "violations": error}
    s = json.loads(summary_file.read_text())
    margins = {key: s["clearance_m"][key] - s["safety_distance_m"][who] for key, who in CLEARANCES if s["clearance_m"].get(key) is not None}
    margins["asv_separation"] = s["asv_separation_min_m"] - s["safety_distance_m"]["asv"]
    worst = min(margins, key=margins.get)
    return row | {
        "outcome": s["outcome"], "complete": s["complete"], "steps": s["steps"], "final_m": s["final_distance_to_goal_m"],
        "worst_margin_m": margins[worst], "worst_margin_of": worst, "hull_gap_m": s["hull_gap_min_m"],
        "formation_max_m": s["formation_error_m"]["max"], "iterations_median": s["admm_iterations"]["median"],
        "iterations_p90": s["admm_iterations"]["p90"], "reused": s.get("reused_predictions", 0),
        "dropped": (s.get("link") or {}).get("injected", {}).get("drop", 0), "solver_faults": s["solver_faults"]["total"],
        "violations": " ".join(s["violations"]),
    }  # fmt: skip


def run_fault_study(
    out: Path, scenario: str = "rotterdam", seeds: tuple[int, ...] = (1, 2, 3), jobs: int = 1, deadline: float = 0.05,
    burst_at: float = 120.0, only: tuple[str, ...] = (), timeout: float = 3600.0, progress: Callable[[int, int, dict], None] | None = None,
) -> list[dict]:
    """Run the study's cases (``only``: those whose names start so), write its CSV, table and figure; its rows."""
    from cfot.config import load_config

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dt = load_config(scenario).scenario.dt
    burst_file = out / "burst.toml"
    write_burst(burst_file, burst_at, dt)
    chosen = [c for c in cases(dt, burst_file, burst_at) if not only or any(c.name.startswith(o) for o in only)]
    if not chosen:
        raise ValueError(f"no case of the study starts with {', '.join(only)}; the cases are {', '.join(c.name for c in cases(dt, burst_file, burst_at))}")
    todo = [(case, seed) for case in chosen for seed in case.seeds(tuple(seeds))]
    rows: list[dict] = []

    def one(item: tuple[Case, int]) -> dict:
        row = run_one(*item, out, scenario, deadline, timeout)
        rows.append(row)
        if progress is not None:
            progress(len(rows), len(todo), row)
        return row

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        ordered = list(pool.map(one, todo))
    header = f"{scenario}, constant configuration, lockstep, --deadline {deadline:g}, seeds {' '.join(map(str, seeds))}"
    _write_csv(out / CSV_NAME, ordered)
    (out / TABLE_NAME).write_text(table(ordered, chosen, header))
    _plot(out / FIGURE_NAME, ordered, chosen, header)
    return ordered


def table(rows: list[dict], chosen: list[Case], header: str) -> str:
    """The markdown table: a row per case, the worst over its runs (the median of the iterations' medians)."""
    lines = [
        f"{header}; per case the worst over its runs",
        "",
        "| case | runs | outcomes | final error m | worst clearance margin m | hull gap m | formation max m | ADMM iter. median / p90 | reused | solver faults |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for case in chosen:
        mine = [r for r in rows if r["case"] == case.name]
        ok = [r for r in mine if r["outcome"] != "error"]
        outcomes = ", ".join(f"{o} {sum(r['outcome'] == o for r in mine)}" for o in sorted({r["outcome"] for r in mine}))
        if not ok:
            lines.append(f"| {case.name} | {len(mine)} | {outcomes} | - | - | - | - | - | - | - |")
            continue
        worst = min(ok, key=lambda r: r["worst_margin_m"])
        lines.append(
            f"| {case.name} | {len(mine)} | {outcomes} | {max(r['final_m'] for r in ok):.3f} | {worst['worst_margin_m']:+.3f} ({worst['worst_margin_of']}) "
            f"| {min(r['hull_gap_m'] for r in ok):.3f} | {max(r['formation_max_m'] for r in ok):.3f} "
            f"| {np.median([r['iterations_median'] for r in ok]):.0f} / {max(r['iterations_p90'] for r in ok):.0f} "
            f"| {max(r['reused'] for r in ok)} | {max(r['solver_faults'] for r in ok)} |"
        )  # fmt: skip
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def _plot(path: Path, rows: list[dict], chosen: list[Case], header: str) -> None:
    """Per case, each run's worst clearance margin, hull gap and formation deviation (a point a run)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), sharey=True)
    y = np.arange(len(chosen))
    panels = (("worst_margin_m", "worst clearance margin over safety distance (m)", 0.0),
              ("hull_gap_m", "smallest hull gap (m)", 0.0), ("formation_max_m", "worst formation deviation (m)", None))  # fmt: skip
    for ax, (key, label, line) in zip(axes, panels):
        for j, case in enumerate(chosen):
            values = [r[key] for r in rows if r["case"] == case.name and r["outcome"] != "error"]
            ax.plot(values, [j] * len(values), "o", color="tab:red" if any(v < 0 for v in values) and line is not None else "tab:blue")
        if line is not None:
            ax.axvline(line, color="k", lw=0.8)
        elif all(r[key] > 0 for r in rows if r["outcome"] != "error"):
            ax.set_xscale("log")  # from mm to metres
        ax.set_xlabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_yticks(y, [c.name for c in chosen])
    axes[0].invert_yaxis()
    fig.suptitle(header, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in name.split(":")[0]).strip("-").replace("--", "-")
