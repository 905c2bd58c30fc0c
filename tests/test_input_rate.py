"""The ASV's input rate weight (``AsvSettings.input_rate_scale``, on the coupled plant by default): what it
does to the loop's poles, that the controller measures it from its last command, on which plants it
applies, and bad values refused."""

from __future__ import annotations

import dataclasses
import importlib.util
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cfot.agents.controller import AsvSettings
from cfot.config import config_from_scenario
from cfot.plant.scenario import load_scenario, parse_scenario
from cfot.simulation import build, initial_states, negotiate, open_step

ROOT = Path(__file__).resolve().parents[1]


def _poles_module():
    spec = importlib.util.spec_from_file_location("asv_loop_poles", ROOT / "benchmarks" / "asv_loop_poles.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_rate_weight_takes_the_period_2_ringing_out_of_the_asv_loop():
    """At rest on its own model the ASV's MPC has a real pole at -0.63 (a command alternating in sign,
    decaying by that factor each sample); with input_rate_scale 100 every pole has a real part above
    -0.25 and the loop stays stable."""
    poles = _poles_module().closed_loop_poles
    plain = poles(AsvSettings(input_rate_scale=0.0))
    assert plain.real.min() < -0.6
    rated = poles(AsvSettings(input_rate_scale=100.0))
    assert rated.real.min() > -0.25
    assert np.abs(rated).max() < 1.0


def _first_command(asv_settings: AsvSettings, last: np.ndarray | None = None) -> np.ndarray:
    """ASV 1's command in Rotterdam's first step (its last command ``last``, if given, instead of rest)."""
    config = config_from_scenario(load_scenario("rotterdam"))
    sim = build(dataclasses.replace(config, asv=asv_settings))
    if last is not None:
        sim.asvs[0]._last_tau = np.asarray(last, float)
    obj, asvs, _ = initial_states(sim)
    words = negotiate(sim, open_step(sim, 0.0, obj, asvs, [None] * len(asvs)))
    tau, _ = sim.asvs[0].command(words[0])
    return tau


def test_the_rate_is_measured_from_the_last_command():
    """From rest (its last command zero) an ASV whose rate weight is overwhelming commands next to
    nothing, where the same ASV without the weight commands a thrust; told that its last command was
    another input (its plan's seed is still zero), it holds that input instead."""
    plain = np.abs(_first_command(AsvSettings(input_rate_scale=0.0))).max()
    assert plain > 0.05
    assert np.abs(_first_command(AsvSettings(input_rate_scale=1e9, input_rate_plants="both"))).max() < 0.05 * plain
    last = np.array([0.6, -0.3, 0.05])
    held = _first_command(AsvSettings(input_rate_scale=1e9, input_rate_plants="both"), last)
    assert np.abs(held - last).max() < 0.1 * np.abs(last).max()  # the negotiation's penalty, grown to meet the word, pulls it a little


def test_the_weight_applies_on_the_plants_it_names():
    """On by default on the coupled plant (where the ASV rings against its line), off on the ideal one."""
    assert AsvSettings().on_plant("coupled").input_rate_scale == 10.0
    assert AsvSettings().on_plant("ideal").input_rate_scale == 0.0
    assert AsvSettings(input_rate_plants="both").on_plant("ideal").input_rate_scale == 10.0
    assert AsvSettings(input_rate_plants="none").on_plant("coupled").input_rate_scale == 0.0
    with pytest.raises(ValueError, match="input_rate_plants"):
        AsvSettings(input_rate_plants="sometimes")


def test_a_run_builds_its_asvs_with_the_plants_weight():
    config = config_from_scenario(load_scenario("rotterdam"))
    assert build(config).asvs[0].settings.input_rate_scale == 0.0
    coupled = build(dataclasses.replace(config, plant="coupled"))
    assert coupled.asvs[0].settings.input_rate_scale == 10.0


@pytest.mark.parametrize("value", [-1.0, float("inf"), float("nan")])
def test_a_bad_rate_scale_is_refused_naming_it(value):
    with pytest.raises(ValueError, match="input_rate_scale"):
        AsvSettings(input_rate_scale=value)


def test_a_command_not_applied_leaves_the_last_input_unknown():
    """A command the process does not send (its vessel's autopilot drives it) is not the rate term's start."""
    config = config_from_scenario(load_scenario("rotterdam"))
    sim = build(dataclasses.replace(config, asv=AsvSettings(input_rate_scale=100.0, input_rate_plants="both")))
    obj, asvs, _ = initial_states(sim)
    words = negotiate(sim, open_step(sim, 0.0, obj, asvs, [None] * len(asvs)))
    asv = sim.asvs[0]
    tau, _ = asv.command(words[0])
    np.testing.assert_array_equal(asv._last_tau, tau)
    asv.command(words[0], applied=False)
    assert asv._last_tau is None


def test_a_scenario_sets_the_rate_scale_and_a_negative_one_is_refused():
    text = (ROOT / "plant" / "scenarios" / "rotterdam.toml").read_text()
    good = parse_scenario(tomllib.loads(text + "\n[asv]\ninput_rate_scale = 100.0\n"), "rate.toml")
    assert config_from_scenario(good).asv.input_rate_scale == 100.0
    with pytest.raises(ValueError, match="input_rate_scale"):
        config_from_scenario(parse_scenario(tomllib.loads(text + "\n[asv]\ninput_rate_scale = -1.0\n"), "rate.toml"))
