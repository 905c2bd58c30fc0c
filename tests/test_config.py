"""One configuration path: a scenario file becomes one validated Config, built the same
way by cfot simulate, cfot run and each standalone process, so that a process refuses
exactly what cfot simulate refuses, with the same message, before it opens a session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cfot import cli
from cfot.config import CLOCKS, CONFIGURATIONS, TABLES, Config, ProcessOptions, load_config
from cfot.plant.scenario import ScenarioError, load_scenario
from cfot.plant.kinds import PLANT_KINDS
from cfot.plant.vessel import DAMPING_KINDS
from cfot.world import ALLOCATIONS

ROTTERDAM = (Path(__file__).resolve().parents[1] / "plant" / "scenarios" / "rotterdam.toml").read_text()

#: Files that only the whole configuration refuses (the scenario's own parser accepts each).
BAD_TABLES = {
    "horizons_differ": ("[asv]\nhorizon = 12\n", "the object's horizon (10) must equal the ASVs' (12)"),
    "unknown_table": ("[mpc]\nhorizon = 10\n", "[mpc]: unknown table"),
    "unknown_key": ("[admm]\nrho_max = 3.0\n", "[admm].rho_max: unknown key"),
    "ill_typed": ("[run]\ngoal_tolerance = \"close\"\n", "[run].goal_tolerance"),
    "bad_damping": ("[run]\ndamping = \"quadratic\"\n", "run.damping must be one of"),
}


@pytest.fixture(params=sorted(BAD_TABLES))
def bad_file(request, tmp_path) -> tuple[Path, str]:
    table, expected = BAD_TABLES[request.param]
    path = tmp_path / f"{request.param}.toml"
    path.write_text(ROTTERDAM + "\n" + table)
    load_scenario(path)  # the file itself parses: only the configuration refuses it
    return path, expected


def test_a_bad_configuration_is_refused_naming_the_file_and_what_is_wrong(bad_file):
    path, expected = bad_file
    with pytest.raises(ScenarioError) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}:") and expected in str(err.value)


def _refusal(argv: list[str], capsys) -> tuple[int, str]:
    code = cli.main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("participant", [["coordinator"], ["agent", "--id", "2"], ["plant"]], ids=lambda p: p[0])
def test_each_process_refuses_what_simulate_refuses_with_the_same_message_before_opening_a_session(bad_file, participant, nothing_starts, capsys, tmp_path):
    path, expected = bad_file
    simulated = _refusal(["simulate", "--scenario", str(path), "--out", str(tmp_path / "sim"), "--quiet"], capsys)
    alone = _refusal([*participant, "--scenario", str(path)], capsys)
    assert simulated[0] == 2 and expected in simulated[1]
    assert alone == simulated
    assert not (tmp_path / "sim").exists(), "simulate created its output directory for a refused file"


def test_run_refuses_it_too_before_starting_anything(bad_file, capsys, tmp_path, monkeypatch):
    import cfot.launch

    monkeypatch.setattr(cfot.launch, "launch", lambda *a, **k: pytest.fail("cfot run started its processes"))
    path, _ = bad_file
    simulated = _refusal(["simulate", "--scenario", str(path), "--quiet"], capsys)
    assert _refusal(["run", "--scenario", str(path), "--out", str(tmp_path / "run")], capsys) == simulated


def test_the_coordinator_as_a_process_refuses_it_with_the_same_line(tmp_path):
    """As a user meets it: the standalone command, a real process, its standard error."""
    path = tmp_path / "horizons.toml"
    path.write_text(ROTTERDAM + "\n[object]\nhorizon = 8\n")
    runs = [
        subprocess.run([sys.executable, "-m", "cfot.cli", *argv, "--scenario", str(path)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        for argv in (["simulate", "--quiet"], ["coordinator", "--connect", "tcp/127.0.0.1:9"])
    ]
    assert [r.returncode for r in runs] == [2, 2]
    assert runs[0].stderr == runs[1].stderr == f"cfot: {path}: the object's horizon (8) must equal the ASVs' (10)\n"


def test_every_command_takes_its_choices_from_the_one_list():
    parser = cli.parser()
    sub = next(a for a in parser._actions if a.dest == "command")  # argparse has no public accessor
    for name, sp in sub.choices.items():
        for action in sp._actions:
            if action.dest == "config":
                assert tuple(action.choices) == CONFIGURATIONS, name
            if action.dest == "plant":
                assert tuple(action.choices) == PLANT_KINDS, name
            if action.dest == "clock":
                assert tuple(action.choices) == CLOCKS, name
    assert tuple(ALLOCATIONS) == CONFIGURATIONS, "a configuration without an allocation, or the reverse"
    assert "linear" in DAMPING_KINDS


def test_the_configuration_holds_every_table_a_scenario_may_hold():
    config = load_config("rotterdam")
    assert all(hasattr(config, name) for name in TABLES)
    with pytest.raises(ValueError, match="configuration must be one of"):
        Config(scenario=config.scenario, configuration="loose")


@pytest.mark.parametrize("field,value", [("time_scale", 0.0), ("time_scale", -1.0), ("time_scale", float("nan")), ("deadline", float("inf")), ("startup", 0.0)])
def test_process_options_refuse_times_that_are_not_positive_and_finite(field, value):
    with pytest.raises(ValueError, match=field):
        ProcessOptions(**{field: value})


def test_a_route_longer_than_a_run_can_hold_is_refused_naming_its_length(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text('name = "long"\ndt = 1.0\nspeed = 0.2\nwaypoints = [[0.0, 0.0], [2000.0, 0.0], [2000.0, 1000.0]]\n')
    with pytest.raises(ScenarioError, match=r"the route is 3000 m long.*longer than a run can hold \(run.max_duration = 14400 s\)"):
        load_config(path)
    path.write_text(path.read_text() + "[run]\nmax_duration = 20000.0\n")
    assert load_config(path).run.max_duration == 20000.0  # a longer run, asked for


def test_every_per_plant_setting_names_its_plants_the_same_way():
    """The four settings that hold on some plants only (the current estimate, the turn margin,
    the stop easing, the ASVs' input rate) each take any of PLANT_CHOICES, apply where it names,
    and refuse anything else naming themselves."""
    import dataclasses

    from cfot.agents.controller import AsvSettings
    from cfot.config import RunSettings
    from cfot.coordinator.object_mpc import ObjectSettings
    from cfot.plant.kinds import PLANT_CHOICES, applies_on

    assert [applies_on(c, p) for c in PLANT_CHOICES for p in PLANT_KINDS] == [True, False, False, True, True, True, False, False]
    for cls, field in ((RunSettings, "current_estimate"), (ObjectSettings, "turn_margin_plants"), (RunSettings, "stop_easing_plants"), (AsvSettings, "input_rate_plants")):
        for choice in PLANT_CHOICES:
            assert getattr(cls(**{field: choice}), field) == choice
        with pytest.raises(ValueError, match=field):
            cls(**{field: "sometimes"})
    assert RunSettings(current_estimate="coupled").estimates_current("coupled") and not RunSettings(current_estimate="coupled").estimates_current("ideal")
    assert dataclasses.replace(AsvSettings(), input_rate_plants="ideal").on_plant("coupled").input_rate_scale == 0.0
