"""The coordinator's stopping rule: the residuals it computes are the ones each ASV finds in step 3."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.optim.exchange import positions_ahead, stand_in
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, initial_states, open_step

STEPS = 28  # Rotterdam: steps 16, 26 and 27 take two iterations, the others one


@pytest.fixture(scope="module")
def negotiated():
    """Each iteration of Rotterdam's first steps: (step, the coordinator's residuals, the ASVs' own, final)."""
    sim = build(config_from_scenario(load_scenario("rotterdam")))
    obj, asvs, _ = initial_states(sim)
    coord, sc, plant = sim.coordinator, sim.config.scenario, sim.plant
    others = [None] * len(asvs)
    rows = []
    for k in range(STEPS):
        replies = open_step(sim, k * sc.dt, obj, asvs, others)
        theirs, finals = [], []
        while True:
            words, final = coord.iterate(replies)
            finals.append(final)
            if final:
                theirs.append([asv.conclude(words[i]) for i, asv in enumerate(sim.asvs)])
                break
            replies = [asv.respond(words[i]) for i, asv in enumerate(sim.asvs)]
            theirs.append([r.residuals for r in replies])
        record = coord.finish()
        rows += [(k, ours, mine, final) for ours, mine, final in zip(record.residuals, theirs, finals, strict=True)]
        commands = [asv.command(words[i]) for i, asv in enumerate(sim.asvs)]
        others = [positions_ahead(asv.prediction.states[:, :2]) for asv in sim.asvs]  # as cfot.simulation.run
        step = plant.step(obj, asvs, record.object_force, np.array([c[0] for c in commands]), np.array([c[1] for c in commands]))
        obj, asvs = step.object_state, step.asv_states
    return rows, sim


def test_the_coordinator_finds_each_asvs_own_residuals_bitwise(negotiated):
    rows, _ = negotiated
    for k, ours, theirs, _ in rows:
        assert ours == theirs, k  # Residuals compare by value: the same floats


def test_the_words_are_final_exactly_when_every_asv_has_converged_or_at_the_cap(negotiated):
    rows, sim = negotiated
    cap = sim.coordinator.max_iterations
    steps = sorted({k for k, *_ in rows})
    assert steps == list(range(STEPS))
    for k in steps:
        its = [(ours, final) for kk, ours, _, final in rows if kk == k]
        assert [final for _, final in its] == [False] * (len(its) - 1) + [True]
        for s, (ours, final) in enumerate(its, start=1):
            assert final == (all(r.converged for r in ours) or s >= cap), (k, s)
    assert any(len([1 for kk, *_ in rows if kk == k]) > 1 for k in steps), "no step took two iterations: the test shows little"


def first_replies(sim):
    """The ASVs' replies to the opening words of Rotterdam's first step."""
    obj, asvs, _ = initial_states(sim)
    return open_step(sim, 0.0, obj, asvs, [None] * len(asvs))


def test_a_stand_in_reply_does_not_hold_up_the_rule():
    sim = build(config_from_scenario(load_scenario("rotterdam")))
    replies = first_replies(sim)
    far = dataclasses.replace(replies[0].prediction, states=replies[0].prediction.states + 100.0)  # nowhere near its word
    replies[0] = stand_in(dataclasses.replace(replies[0], prediction=far))
    sim.coordinator.iterate(replies)
    ours = sim.coordinator.finish().residuals[-1]
    assert (ours[0].primal, ours[0].dual) == (0.0, 0.0)
    assert ours[1].primal > 0.0 and ours[2].primal > 0.0


def test_the_cap_makes_the_words_final_converged_or_not():
    config = config_from_scenario(load_scenario("rotterdam"))
    sim = build(dataclasses.replace(config, admm=dataclasses.replace(config.admm, max_iterations=1, eps_abs=1e-12, eps_rel=0.0)))
    _, final = sim.coordinator.iterate(first_replies(sim))
    assert final and not all(r.converged for r in sim.coordinator.finish().residuals[-1])


def test_a_round_of_stand_ins_only_makes_the_words_final():
    """Nobody answered (all quiet): the words are as good as they will get, so they are final at once
    rather than after another round's deadline; each ASV applies its plan when it hears them."""
    sim = build(config_from_scenario(load_scenario("rotterdam")))
    replies = [stand_in(r) for r in first_replies(sim)]
    _, final = sim.coordinator.iterate(replies)
    assert final and sim.coordinator.finish().iterations == 1
