"""A campaign's ``summary.md`` and ``outcomes.png``, from its rows."""

from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path

import numpy as np

from cfot.outcome import OUTCOMES, VIOLATIONS
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS

MARGINS = (
    ("object_static_margin_m", "object to a static obstacle's edge", OBJECT_LIMITS.safety_distance),
    ("asv_static_margin_m", "ASV to a static obstacle's edge", ASV_LIMITS.safety_distance),
    ("object_moving_margin_m", "object to a moving obstacle's edge", OBJECT_LIMITS.safety_distance),
    ("asv_moving_margin_m", "ASV to a moving obstacle's edge", ASV_LIMITS.safety_distance),
    ("asv_separation_margin_m", "ASV to ASV (centres)", ASV_LIMITS.safety_distance),
)
PERCENTILES = (
    ("formation_error_max_m", "worst formation error (m)"),
    ("tension_max_n", "largest towline tension (N)"),
    ("cross_track_free_median_m", "median cross-track error in free water (m)"),
    ("iterations_median", "ADMM iterations, median"),
    ("iterations_p99", "ADMM iterations, p99"),
    ("at_cap_fraction", "fraction of steps at the iteration cap"),
    ("step_ms_median", "step time, median (ms)"),
    ("step_ms_p99", "step time, p99 (ms)"),
    ("wall_s", "wall time of a run (s)"),
)


def _values(rows: list[dict], key: str) -> np.ndarray:
    v = [row.get(key) for row in rows]
    return np.array([x for x in v if isinstance(x, (int, float)) and not (isinstance(x, float) and math.isnan(x))], float)


def write_summary(path: Path, result, meta: dict) -> None:
    rows = result.rows
    n = len(rows)
    outcomes = Counter(row["outcome"] for row in rows)
    lines = [
        f"# Campaign: seed {meta['seed']}, {n} scenarios, {meta['configuration']} configuration, {meta.get('plant', 'ideal')} plant",
        "",
        f"Run with {meta['jobs']} worker processes in {result.wall_s:.0f} s of wall time "
        f"(load average over 1, 5, 15 min at the start {', '.join(f'{x:.2f}' for x in meta['load_start'])}, "
        f"at the end {', '.join(f'{x:.2f}' for x in os.getloadavg())}, on {os.cpu_count()} cores). "
        f"Generator: `{meta['settings']}`.",
        f"{result.drawn} scenarios drawn, {result.drawn - n} discarded as impossible"
        + (": " + ", ".join(f"{k} {v}" for k, v in sorted(result.discarded.items())) if result.discarded else "")
        + " (a scenario can have more than one reason; cfot.campaign.feasibility).",
        "",
        "## Outcomes",
        "",
        "| outcome | count | share |",
        "|---|---:|---:|",
    ]
    lines += [f"| {o} | {outcomes.get(o, 0)} | {100 * outcomes.get(o, 0) / n:.1f} % |" for o in OUTCOMES]
    violations = Counter(v for row in rows for v in (row.get("violations") or "").split(";") if v)
    lines += ["", "## Violations (runs with each)", "", "| violation | runs |", "|---|---:|"]
    lines += [f"| {v} | {violations[v]} |" for v in VIOLATIONS if violations.get(v)]
    lines += [f"| {v} | {c} |" for v, c in sorted(violations.items()) if v not in VIOLATIONS]
    lines += ["", "## Worst clearances (clearance minus safety distance; negative: violated)", "",
              "| between | safety (m) | runs | worst (m) | seed | p5 (m) | median (m) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for key, text, safety in MARGINS:
        present = [row for row in rows if isinstance(row.get(key), (int, float))]
        if not present:
            lines.append(f"| {text} | {safety:.4g} | 0 | - | - | - | - |")
            continue
        worst = min(present, key=lambda r: r[key])
        v = _values(present, key)
        lines.append(f"| {text} | {safety:.4g} | {len(v)} | {worst[key]:.3f} | {worst['seed']} | {np.percentile(v, 5):.3f} | {np.median(v):.3f} |")
    lines += ["", "## Percentiles over the runs", "", "| figure | runs | p5 | median | p95 | max |", "|---|---:|---:|---:|---:|---:|"]
    for key, text in PERCENTILES:
        v = _values(rows, key)
        if v.size:
            lines.append(f"| {text} | {v.size} | {np.percentile(v, 5):.4g} | {np.median(v):.4g} | {np.percentile(v, 95):.4g} | {v.max():.4g} |")
    lines += ["", "## Outcomes by encounter kind", "", "| kind | runs | " + " | ".join(OUTCOMES) + " |", "|---|---:|" + "---:|" * len(OUTCOMES)]
    kinds = sorted({k for row in rows for k in str(row.get("encounters", "")).split(";") if k})
    for kind in kinds:
        having = [row for row in rows if kind in str(row.get("encounters", "")).split(";")]
        counts = Counter(row["outcome"] for row in having)
        lines.append(f"| {kind} | {len(having)} | " + " | ".join(str(counts.get(o, 0)) for o in OUTCOMES) + " |")
    lines += ["", "Every run that did not end `reached` is in `failed/<seed>.toml`: `cfot simulate --scenario failed/<seed>.toml` runs it alone.", ""]
    path.write_text("\n".join(lines))


def write_figure(path: Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"reached": "tab:green", "failed": "tab:red", "held": "tab:orange"}
    fig, (bars, scatter, broken) = plt.subplots(1, 3, figsize=(16, 4.6))
    counts = Counter(row["outcome"] for row in rows)
    bars.bar(OUTCOMES, [counts.get(o, 0) for o in OUTCOMES], color=[colours[o] for o in OUTCOMES])
    bars.set_ylabel("scenarios")
    bars.set_title("outcomes")
    for outcome in OUTCOMES:
        pick = [row for row in rows if row["outcome"] == outcome and isinstance(row.get("length_m"), (int, float))]
        if not pick:
            continue
        margin = [min((row.get(k) for k, _, _ in MARGINS if isinstance(row.get(k), (int, float))), default=np.nan) for row in pick]
        scatter.scatter([row["length_m"] for row in pick], margin, s=14, color=colours[outcome], label=outcome)
    scatter.axhline(0.0, color="k", lw=0.8)
    scatter.set_xlabel("route length (m)")
    scatter.set_ylabel("smallest clearance minus safety distance (m)")
    scatter.set_title("worst margin of each run")
    scatter.legend()
    violations = Counter(v for row in rows for v in (row.get("violations") or "").split(";") if v)
    names = [v for v in VIOLATIONS if violations.get(v)] + sorted(v for v in violations if v not in VIOLATIONS)
    broken.barh(range(len(names)), [violations[v] for v in names], color="tab:red")
    broken.set_yticks(range(len(names)), [v if len(v) < 40 else v[:37] + "..." for v in names], fontsize=8)
    broken.invert_yaxis()
    broken.set_xlabel("runs")
    broken.set_title("runs with each violation")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
