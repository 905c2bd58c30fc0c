"""The ``cfot`` command.

    cfot simulate [--scenario NAME|FILE] [--config constant|towline] [--plant ideal|coupled] [--out DIR]
    cfot run      (the same, plus --clock lockstep|realtime, --time-scale, --router): every vessel its own process
    cfot plant | coordinator | agent --id I   one participant of a distributed run (with the Zenoh flags)
    cfot study linearization [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from cfot.config import CLOCKS, CONFIGURATIONS, Config, load_config
from cfot.plant.scenario import ScenarioError, builtin_scenarios
from cfot.plant.simulator import PLANT_KINDS
from cfot.protocol.session import add_connection_arguments


def _config(args: argparse.Namespace) -> Config | None:
    """The run's configuration from the command line's scenario and choices; None (said why) if refused.

    Every command builds it the same way, before it creates or opens anything.
    """
    try:
        return load_config(args.scenario, args.config, getattr(args, "plant", "ideal"))
    except ScenarioError as err:
        print(f"cfot: {err}", file=sys.stderr)
        return None


def _simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from cfot.simulation import build, run

    config = _config(args)
    if config is None:
        return 2
    scenario = config.scenario
    out = Path(args.out or f"runs/{scenario.name}-{args.config}-{args.plant}")
    out.mkdir(parents=True, exist_ok=True)
    sim = build(config)
    with tqdm(total=100, unit="%", desc=f"{scenario.name} ({args.config}, {args.plant})", disable=args.quiet, mininterval=0.5) as bar:

        def progress(k: int, fraction: float) -> None:
            bar.n = round(100 * fraction)
            bar.set_postfix(step=k, refresh=False)
            bar.refresh()

        results = run(sim, progress)
    np.savez_compressed(out / "results.npz", **results)
    return _report(results, scenario, config, sim.force_limits, out, args)


def _report(results, scenario, config, force_limits, out: Path, args: argparse.Namespace, meta: dict | None = None) -> int:
    """summary.json, the figures and a line of figures for a finished run; 0 if it reached the goal."""
    from cfot.figures import Limits, write_figures
    from cfot.summary import summarise

    lo, hi = force_limits
    towline = config.configuration == "towline"
    span_range = (config.allocation.span_min, config.allocation.span_max) if towline else None
    angle_range = tuple(np.degrees([config.allocation.angle_min, config.allocation.angle_max])) if towline else None
    limits = Limits(object_force_min=tuple(lo), object_force_max=tuple(hi), span_range=span_range, angle_range_deg=angle_range)
    info = {"scenario": scenario.name, "configuration": config.configuration, "plant": config.plant, "source": scenario.source}
    summary = summarise(results, scenario.waypoints_array(), info | (meta or {}))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not args.no_figures:
        write_figures(results, out, limits, title=f"{scenario.name}, {config.configuration} configuration, {config.plant} plant")
    print(
        f"{'reached' if summary['reached_goal'] else 'did NOT reach'} the goal in {summary['duration_s']:.0f} s "
        f"({summary['final_distance_to_goal_m']:.3f} m from it); median cross-track {summary['cross_track_error_m']['median']:.3f} m; "
        f"ADMM iterations median {summary['admm_iterations']['median']:.0f}; step median {summary['step_ms']['median']:.1f} ms. "
        f"Results in {out}/"
    )
    return 0 if summary["reached_goal"] else 1


def _options(args: argparse.Namespace, out: str | None = None):
    from cfot.config import ProcessOptions

    return ProcessOptions(
        run=args.run,
        scenario=args.scenario,
        configuration=args.config,
        plant=getattr(args, "plant", "ideal"),
        clock=args.clock,
        time_scale=args.time_scale,
        deadline=args.deadline,
        startup=args.startup,
        out=out if out is not None else getattr(args, "out", None),
    )


def _participant(args: argparse.Namespace) -> int:
    from cfot.protocol.session import ConnectionSettings

    config = _config(args)  # refused, as cfot simulate refuses it, before a session is opened
    if config is None:
        return 2
    options = _options(args)
    connection = ConnectionSettings.from_args(args)
    if args.command == "plant":
        from cfot.plant_process import main as plant_main

        return plant_main(config, options, connection)
    if args.command == "coordinator":
        from cfot.coordinator.process import main as coordinator_main

        return coordinator_main(config, options, connection)
    from cfot.agents.process import main as agent_main

    return agent_main(config, options, connection, args.id)


def _router(args: argparse.Namespace) -> int:
    from cfot.launch import router_main

    return router_main(args.listen or ["tcp/127.0.0.1:7447"])


def _run(args: argparse.Namespace) -> int:
    from cfot.launch import LaunchError, launch
    from cfot.simulation import build

    config = _config(args)  # refuses a bad file before anything starts
    if config is None:
        return 2
    scenario = config.scenario
    out = Path(args.out or f"runs/{scenario.name}-{args.config}-{args.plant}-distributed")
    out.mkdir(parents=True, exist_ok=True)
    results_file = out / "results.npz"
    results_file.unlink(missing_ok=True)
    options = _options(args, out=str(out))
    try:
        code = launch(options, n_asv=3, router=args.router, log_dir=out / "logs")
    except LaunchError as err:
        print(f"cfot run: {err}; every process it started is stopped", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("cfot run: interrupted; every process it started is stopped", file=sys.stderr)
        return 130
    if not results_file.exists():
        print(f"cfot run: the plant exited with code {code} without writing {results_file}", file=sys.stderr)
        return 3
    results = dict(np.load(results_file))
    sim = build(config)  # for the force limits the figures draw
    return _report(results, scenario, config, sim.force_limits, out, args, {"clock": args.clock, "distributed": True})


def _study(args: argparse.Namespace) -> int:
    from cfot.study import run_linearization_study

    out = Path(args.out or "runs/linearization")
    out.mkdir(parents=True, exist_ok=True)
    table = run_linearization_study(out)
    for a, e1, e2 in zip(table["angles_deg"], table["scenario1"], table["scenario2"]):
        print(f"{a:5.0f} deg  scenario 1: {e1:.4f} m  scenario 2: {e2:.4f} m")
    print(f"Results in {out}/")
    return 0


def _scenario_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="rotterdam", help=f"a builtin scenario ({', '.join(builtin_scenarios())}) or a TOML file")
    p.add_argument("--config", choices=CONFIGURATIONS, default="constant", help="constant configuration or towline model")
    p.add_argument("--run", default="cfot", help="run id: the Zenoh key namespace cfot/<run>/")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (reproducible) or realtime")
    p.add_argument("--time-scale", type=float, default=1.0, help="realtime: simulated seconds per wall second")
    p.add_argument("--deadline", type=float, default=10.0, help="s a lockstep wait lasts before a message counts as lost")
    p.add_argument("--startup", type=float, default=60.0, help="s the plant waits for every participant to join")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cfot", description="Cooperative floating object transport with distributed MPC")
    sub = p.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run the transport system in one process")
    sim.add_argument("--scenario", default="rotterdam", help=f"a builtin scenario ({', '.join(builtin_scenarios())}) or a TOML file")
    sim.add_argument("--config", choices=CONFIGURATIONS, default="constant", help="constant configuration or towline model")
    sim.add_argument("--plant", choices=PLANT_KINDS, default="ideal", help="the paper's ideal plant or the coupled catenary plant")
    sim.add_argument("--out", help="output directory (default runs/<scenario>-<config>-<plant>)")
    sim.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)
    runp = sub.add_parser("run", help="run the transport system with every vessel its own process (the main job)")
    _scenario_flags(runp)
    runp.add_argument("--plant", choices=PLANT_KINDS, default="ideal", help="the paper's ideal plant or the coupled catenary plant")
    runp.add_argument("--out", help="output directory (default runs/<scenario>-<config>-<plant>-distributed)")
    runp.add_argument("--router", action="store_true", help="start a Zenoh router process too; the others join it as clients")
    runp.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    runp.set_defaults(func=_run)
    for name, text in (("plant", "the plant process (owns the clock)"), ("coordinator", "the coordinator process"), ("agent", "an ASV agent process")):
        part = sub.add_parser(name, help=text)
        _scenario_flags(part)
        add_connection_arguments(part)
        if name == "plant":
            part.add_argument("--plant", choices=PLANT_KINDS, default="ideal", help="the paper's ideal plant or the coupled catenary plant")
            part.add_argument("--out", help="directory for results.npz")
        if name == "agent":
            part.add_argument("--id", type=int, required=True, help="the ASV's index, 1..N")
        part.set_defaults(func=_participant)
    router = sub.add_parser("router", help="a Zenoh router in a process of its own")
    router.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    router.set_defaults(func=_router)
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
