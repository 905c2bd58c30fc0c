"""The ``cfot`` command.

    cfot simulate [--scenario NAME|FILE] [--config constant|towline] [--plant ideal|coupled] [--out DIR]
    cfot study linearization [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from plant.scenario import ScenarioError, builtin_scenarios, load_scenario


def _simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from cfot.figures import Limits, write_figures
    from cfot.summary import summarise
    from cfot.transport import build, config_from_scenario, run

    try:
        scenario = load_scenario(args.scenario)
        config = config_from_scenario(scenario, configuration=args.config, plant=args.plant)
    except ScenarioError as err:
        print(f"cfot: {err}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/{scenario.name}-{args.config}-{args.plant}")
    out.mkdir(parents=True, exist_ok=True)
    transport = build(config)
    with tqdm(total=100, unit="%", desc=f"{scenario.name} ({args.config}, {args.plant})", disable=args.quiet, mininterval=0.5) as bar:

        def progress(k: int, fraction: float) -> None:
            bar.n = round(100 * fraction)
            bar.set_postfix(step=k, refresh=False)
            bar.refresh()

        results = run(transport, progress)
    np.savez_compressed(out / "results.npz", **results)
    lo, hi = transport.force_limits
    span_range = (config.allocation.span_min, config.allocation.span_max) if args.config == "towline" else None
    angle_range = tuple(np.degrees([config.allocation.angle_min, config.allocation.angle_max])) if args.config == "towline" else None
    limits = Limits(object_force_min=tuple(lo), object_force_max=tuple(hi), span_range=span_range, angle_range_deg=angle_range)
    summary = summarise(
        results,
        scenario.waypoints_array(),
        {"scenario": scenario.name, "configuration": args.config, "plant": args.plant, "source": scenario.source},
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not args.no_figures:
        write_figures(results, out, limits, title=f"{scenario.name}, {args.config} configuration, {args.plant} plant")
    print(
        f"{'reached' if summary['reached_goal'] else 'did NOT reach'} the goal in {summary['duration_s']:.0f} s "
        f"({summary['final_distance_to_goal_m']:.3f} m from it); median cross-track {summary['cross_track_error_m']['median']:.3f} m; "
        f"ADMM iterations median {summary['admm_iterations']['median']:.0f}; step median {summary['step_ms']['median']:.1f} ms. "
        f"Results in {out}/"
    )
    return 0 if summary["reached_goal"] else 1


def _study(args: argparse.Namespace) -> int:
    from cfot.study import run_linearization_study

    out = Path(args.out or "runs/linearization")
    out.mkdir(parents=True, exist_ok=True)
    table = run_linearization_study(out)
    for a, e1, e2 in zip(table["angles_deg"], table["scenario1"], table["scenario2"]):
        print(f"{a:5.0f} deg  scenario 1: {e1:.4f} m  scenario 2: {e2:.4f} m")
    print(f"Results in {out}/")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cfot", description="Cooperative floating object transport with distributed MPC")
    sub = p.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run the transport system in one process")
    sim.add_argument("--scenario", default="rotterdam", help=f"a builtin scenario ({', '.join(builtin_scenarios())}) or a TOML file")
    sim.add_argument("--config", choices=("constant", "towline"), default="constant", help="constant configuration or towline model")
    sim.add_argument("--plant", choices=("ideal", "coupled"), default="ideal", help="the paper's ideal plant or the coupled catenary plant")
    sim.add_argument("--out", help="output directory (default runs/<scenario>-<config>-<plant>)")
    sim.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)
    study = sub.add_parser("study", help="studies of the method")
    study.add_argument("name", choices=("linearization",), help="linearization: Appendix A's linearisation errors")
    study.add_argument("--out", help="output directory (default runs/linearization)")
    study.set_defaults(func=_study)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
