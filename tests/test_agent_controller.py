"""An ASV's controller outside the negotiation's normal course: keeping to a plan without a new word."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.optim.exchange import shifted_word
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, initial_states, negotiate, open_step


@pytest.fixture(scope="module")
def agreed():
    """Rotterdam's first step negotiated to its end: (ASV 1's controller, its final word)."""
    sim = build(config_from_scenario(load_scenario("rotterdam")))
    obj, asvs, _ = initial_states(sim)
    words = negotiate(sim, open_step(sim, 0.0, obj, asvs, [None] * len(asvs)))
    asv = sim.asvs[0]
    asv.command(words[0])
    return asv, words[0]


def test_a_plan_kept_without_a_word_gives_its_input_for_now(agreed):
    asv, word = agreed
    plan = asv.prediction
    tau, tow = asv.command(shifted_word(word, 1), elapsed=1)
    lo, hi = np.asarray(asv.limits.force_min) - word.tow[1], np.asarray(asv.limits.force_max) - word.tow[1]
    assert np.allclose(tow, word.tow[1])
    assert np.allclose(tau, np.clip(plan.inputs[1], np.minimum(lo, hi), hi))
    assert np.allclose(asv.prediction.states[0], plan.states[1])  # what it tells the others starts now
    assert np.allclose(asv.prediction.inputs[-1], plan.inputs[-1])  # the last input is held


def test_a_word_shifted_past_its_horizon_holds_its_last_rows(agreed):
    _, word = agreed
    H = word.expected.shape[0]
    late = shifted_word(word, H + 5)
    assert np.allclose(late.expected, np.repeat(word.expected[-1:], H, 0))
    assert np.allclose(late.object_states, np.repeat(word.object_states[-1:], H + 1, 0))
    assert shifted_word(word, 0) is word
