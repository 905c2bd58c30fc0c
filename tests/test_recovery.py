"""After one ASV is pushed off its plan for one step, the negotiation agrees again within a few steps.

The ASVs are directionally unstable: before the seed of each ASV's MPC was held to its
last plan by feedback (``DiscreteModel.tracking_seed``), a push of 0.1 N for one second
left Rotterdam's negotiation at its 20-iteration cap for the remaining 219 steps and
the ASV drifting up to a metre out of formation.

Written against a small surface of the one-process run: ``build``,
``config_from_scenario``, ``open_step`` and ``negotiate`` of ``cfot.simulation``, the
coordinator's ``finish``, each ASV's ``command`` and the plant's ``step``.
"""

from __future__ import annotations

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.optim.exchange import positions_ahead
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, initial_states, negotiate, open_step

PUSH_STEP = 100  # Rotterdam: after the obstacle, before the AGV; the undisturbed negotiation agrees here
PUSHED = 1  # the port ASV, whose sway-yaw motion the push excites most
AFTER = 20  # steps watched after the push
RECOVERY = 10  # steps by which the negotiation must be back under 3 iterations


def pushed_run(configuration: str, push: np.ndarray) -> tuple[list[int], list[float]]:
    """Rotterdam to PUSH_STEP + AFTER with ``push`` (body frame, N) added to ASV PUSHED's thrust at PUSH_STEP.

    Returns the iterations of every step and ASV PUSHED's distance from its commanded
    formation point (object frame, m) after every step.
    """
    sim = build(config_from_scenario(load_scenario("rotterdam"), configuration=configuration))
    w = sim.world
    obj, asvs, _ = initial_states(sim)
    others = [None] * w.geometry.n_asv
    iterations, off_formation = [], []
    for k in range(PUSH_STEP + AFTER + 1):
        words = negotiate(sim, open_step(sim, k * w.scenario.dt, obj, asvs, others))
        record = sim.coordinator.finish()
        commands = [asv.command(word) for asv, word in zip(sim.asvs, words, strict=True)]
        tau = np.array([c[0] for c in commands])
        tow = np.array([c[1] for c in commands])
        if k == PUSH_STEP:
            tau[PUSHED] += push
        others = [positions_ahead(asv.prediction.states[:, :2]) for asv in sim.asvs]
        step = sim.plant.step(obj, asvs, record.object_force, tau, tow)
        obj, asvs = step.object_state, step.asv_states
        iterations.append(record.iterations)
        c, s = np.cos(obj[2]), np.sin(obj[2])
        in_object_frame = np.array([[c, s], [-s, c]]) @ (asvs[PUSHED, :2] - obj[:2])
        off_formation.append(float(np.hypot(*(in_object_frame - record.offsets_next[PUSHED]))))
    return iterations, off_formation


@pytest.mark.slow
@pytest.mark.parametrize("configuration", ["constant", "towline"])
@pytest.mark.parametrize("push", [(0.0, 0.1, 0.0), (0.0, 5.0, 0.0), (0.0, 0.0, 0.5)], ids=["sway-0.1N", "sway-5N", "yaw-0.5Nm"])
def test_the_negotiation_agrees_again_within_ten_steps_of_a_push(configuration, push):
    """A push for one step moves the ASV off its plan; within 10 steps ADMM is back under 3 iterations and stays
    there, and the ASV is back within 2 eps_con (0.02 m) of its formation point."""
    iterations, off_formation = pushed_run(configuration, np.asarray(push))
    assert max(iterations[PUSH_STEP - 3 : PUSH_STEP + 1]) < 3, "the negotiation was not settled before the push"
    after = iterations[PUSH_STEP + 1 :]
    assert max(after[RECOVERY - 1 :]) < 3, f"iterations after the push: {after}"
    assert max(off_formation[PUSH_STEP + RECOVERY :]) <= 2 * 0.01, f"off formation after the push: {np.round(off_formation[PUSH_STEP:], 3)}"
