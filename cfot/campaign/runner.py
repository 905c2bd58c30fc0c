"""Run a campaign: draw and filter the scenarios, run them in parallel processes, write the rows.

``run_campaign`` writes into ``out``:

- ``campaign.csv``: one row per scenario run (``CSV_COLUMNS``), rewritten as each run ends,
  so that a campaign stopped part way keeps the rows it ran;
- ``summary.md`` and ``outcomes.png`` (``cfot.campaign.report``);
- ``failed/<seed>.toml``: every scenario that did not end ``reached``, a scenario file
  that ``cfot simulate --scenario`` runs alone.

Scenario ``i`` has the seed ``scenario_seed(seed, i)``; the ones the feasibility filter
discards are counted by reason and skipped, and drawing goes on until ``count`` are kept.
Each worker rebuilds its scenario from the seed and runs it from its file text, as
``cfot simulate`` would: ideal plant, the default settings.
"""

from __future__ import annotations

import csv
import math
import multiprocessing
import os
import signal
import threading
import time
import tomllib
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from cfot.campaign.feasibility import TransportNeeds, discards
from cfot.campaign.generate import SEED_STRIDE, GeneratorSettings, generate, scenario_seed
from cfot.campaign.outcome import assess, features
from cfot.campaign.toml import scenario_toml
from cfot.outcome import Limits
from cfot.plant.scenario import parse_scenario

CSV_NAME = "campaign.csv"
FAILED_DIR = "failed"
FEATURES = ("n_waypoints", "length_m", "max_turn_deg", "speed_mps", "n_static", "n_moving", "encounters")
FIGURES = (
    "duration_s",
    "final_distance_m",
    "object_static_clearance_m",
    "object_static_margin_m",
    "asv_static_clearance_m",
    "asv_static_margin_m",
    "object_moving_clearance_m",
    "object_moving_margin_m",
    "asv_moving_clearance_m",
    "asv_moving_margin_m",
    "asv_separation_m",
    "asv_separation_margin_m",
    "hull_gap_m",
    "formation_error_max_m",
    "tension_max_n",
    "cross_track_free_median_m",
    "iterations_median",
    "iterations_p99",
    "iterations_max",
    "at_cap_fraction",
    "step_ms_median",
    "step_ms_p99",
)
CSV_COLUMNS = ("seed", "outcome", "violations", "held_reason") + FEATURES + FIGURES + ("wall_s",)


@dataclass
class CampaignResult:
    """What a campaign found: a row per scenario run, the discards by reason, its wall time."""

    rows: list[dict]
    discarded: Counter = field(default_factory=Counter)
    drawn: int = 0
    wall_s: float = 0.0


def draw_kept(seed: int, count: int, settings: GeneratorSettings, needs: TransportNeeds = TransportNeeds()) -> tuple[list[int], Counter, int]:
    """The seeds of the first ``count`` scenarios the filter keeps, the discards by reason, how many were drawn."""
    kept, discarded, index = [], Counter(), 0
    while len(kept) < count:
        if index >= SEED_STRIDE:
            raise RuntimeError(f"campaign seed {seed}: fewer than {count} feasible scenarios in {SEED_STRIDE} draws")
        s = scenario_seed(seed, index)
        index += 1
        found = discards(generate(s, settings, needs).scenario, needs)
        if found:
            for reason in sorted({d.reason for d in found}):
                discarded[reason] += 1
        else:
            kept.append(s)
    return kept, discarded, index


def run_one(seed: int, settings: GeneratorSettings, configuration: str, plant: str = "ideal") -> tuple[dict, str]:
    """Draw, write and run the scenario of ``seed``; its CSV row and file text."""
    from cfot.config import config_from_scenario
    from cfot.simulation import build, run

    drawn = generate(seed, settings)
    text = scenario_toml(drawn.scenario)
    scenario = parse_scenario(tomllib.loads(text), f"{seed}.toml")
    row = {"seed": seed, **features(scenario), "encounters": drawn.encounters}
    start = time.perf_counter()
    try:
        config = config_from_scenario(scenario, configuration=configuration, plant=plant)
        results = run(build(config))
        row |= assess(results, scenario, Limits.of(config))
    except Exception as err:  # a run that raises is a failed run, with the error as its violation
        row |= {"outcome": "failed", "violations": f"error: {type(err).__name__}: {err}".replace("\n", " ")}
    row["wall_s"] = time.perf_counter() - start
    comments = [
        f"Campaign scenario, seed {seed}: cfot.campaign.generate.generate({seed}"
        + ("" if settings == GeneratorSettings() else f", {settings}")
        + ")",
        f"Encounters: {drawn.encounters} (static: {', '.join(drawn.static_kinds) or '-'}; moving: {', '.join(drawn.moving_kinds) or '-'})",
        f"Outcome in the {configuration} configuration, {plant} plant: {row['outcome']} ({row.get('violations') or 'no violation'})",
        f"Re-run alone: cfot simulate --config {configuration} --plant {plant} --scenario <this file>",
    ]
    return row, scenario_toml(drawn.scenario, comments)


def _cell(value: object) -> object:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=CSV_COLUMNS, extrasaction="raise")
        writer.writeheader()
        for row in sorted(rows, key=lambda r: r["seed"]):
            writer.writerow({key: _cell(row.get(key)) for key in CSV_COLUMNS})


def _terminated(signum, frame) -> None:
    raise SystemExit(128 + signum)


def run_campaign(
    count: int,
    seed: int,
    out: Path,
    configuration: str = "constant",
    jobs: int | None = None,
    settings: GeneratorSettings = GeneratorSettings(),
    progress: Callable[[int, int, dict], None] | None = None,
    plant: str = "ideal",
) -> CampaignResult:
    """Draw ``count`` feasible scenarios of campaign ``seed``, run them on ``jobs`` processes, write ``out``."""
    from cfot.campaign.report import write_figure, write_summary

    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    jobs = jobs or os.cpu_count() or 1
    out = Path(out)
    failed_dir = out / FAILED_DIR
    failed_dir.mkdir(parents=True, exist_ok=True)
    started, load = time.perf_counter(), os.getloadavg()
    seeds, discarded, drawn = draw_kept(seed, count, settings)
    rows = []
    # spawn: each worker imports cfot afresh, with no thread or solver state copied from the parent
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
    previous = signal.signal(signal.SIGTERM, _terminated) if threading.current_thread() is threading.main_thread() else None
    try:
        futures = {pool.submit(run_one, s, settings, configuration, plant): s for s in seeds}
        for future in as_completed(futures):
            try:
                row, text = future.result()
            except Exception as err:  # the worker itself died (run_one catches what a run raises)
                s = futures[future]
                row = {"seed": s, "outcome": "failed", "violations": f"error: worker: {type(err).__name__}: {err}".replace("\n", " ")}
                text = scenario_toml(generate(s, settings).scenario, [f"Campaign scenario, seed {s}; its worker died: {row['violations']}"])
            rows.append(row)
            write_csv(out / CSV_NAME, rows)  # as it goes: a campaign stopped keeps the rows it ran
            if row["outcome"] != "reached":
                (failed_dir / f"{row['seed']}.toml").write_text(text)
            if progress is not None:
                progress(len(rows), len(seeds), row)
    except BaseException:
        # Stopped (Ctrl-C, SIGTERM): the runs in hand go with the campaign, not on for minutes as orphans.
        for process in list(getattr(pool, "_processes", {}).values()):  # no public way to stop a running task
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    else:
        pool.shutdown()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    result = CampaignResult(rows, discarded, drawn, time.perf_counter() - started)
    write_csv(out / CSV_NAME, rows)
    meta = {"count": count, "seed": seed, "configuration": configuration, "plant": plant, "jobs": jobs, "settings": settings, "load_start": load}
    write_summary(out / "summary.md", result, meta)
    write_figure(out / "outcomes.png", rows, f"campaign seed {seed}, {configuration} configuration, {plant} plant, {len(rows)} scenarios")
    return result
