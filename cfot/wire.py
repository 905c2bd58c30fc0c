"""The controllers' words and replies as protocol payloads, both ways.

The negotiation's plain data (``cfot.optim.exchange``) knows nothing of the wire; the
process shells (``cfot.coordinator.process``, ``cfot.agents.process``) convert it here
to and from the messages of ``cfot.protocol.messages``.
"""

from __future__ import annotations

import numpy as np

from cfot.optim.admm import Residuals
from cfot.optim.exchange import AsvReply, CoordinatorWord
from cfot.optim.mpc import Plan
from cfot.protocol.messages import AsvPrediction, CoordinatorPlan


def plan_payload(words: list[CoordinatorWord], stop: bool) -> CoordinatorPlan:
    """A CoordinatorPlan of the coordinator's words to every ASV (``stop``: they are final)."""
    return CoordinatorPlan(
        object_states=words[0].object_states,
        expected=np.stack([w.expected for w in words]),
        tow_forces=np.stack([w.tow for w in words]),
        formation_offsets=np.stack([w.offset for w in words]),
        stop=stop,
    )


def words_of(plan: CoordinatorPlan) -> list[CoordinatorWord]:
    """The coordinator's words to each ASV, from a CoordinatorPlan payload."""
    return [
        CoordinatorWord(
            expected=np.array(plan.expected[i]),
            tow=np.array(plan.tow_forces[i]),
            object_states=np.array(plan.object_states),
            offset=np.array(plan.formation_offsets[i]),
        )
        for i in range(plan.expected.shape[0])
    ]


def prediction_payload(asv: int, reply: AsvReply) -> AsvPrediction:
    """An AsvPrediction for ASV ``asv`` (1-based); residuals of the first iteration are zero, not converged."""
    res = reply.residuals
    return AsvPrediction(
        asv=asv,
        states=reply.prediction.states,
        inputs=reply.prediction.inputs,
        dual=reply.scaled_dual,
        primal_residual=0.0 if res is None else res.primal,
        dual_residual=0.0 if res is None else res.dual,
        primal_tolerance=0.0 if res is None else res.primal_tolerance,
        dual_tolerance=0.0 if res is None else res.dual_tolerance,
        converged=False if res is None else res.converged,
    )


def reply_of(prediction: AsvPrediction, first: bool) -> AsvReply:
    """An AsvReply from an AsvPrediction payload (``first``: the step's first iteration, no residuals yet)."""
    residuals = None
    if not first:
        residuals = Residuals(prediction.primal_residual, prediction.dual_residual, prediction.primal_tolerance, prediction.dual_tolerance)
    plan = Plan(states=np.array(prediction.states), inputs=np.array(prediction.inputs), slack=np.zeros(0))
    return AsvReply(plan, np.array(prediction.dual), residuals)
