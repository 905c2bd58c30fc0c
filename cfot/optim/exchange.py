"""What the coordinator and the ASVs tell each other during a negotiation (plain data).

In one process these objects are handed over directly; across processes the process
shells carry the same fields as protocol messages (``cfot.wire``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.optim.admm import Residuals
from cfot.optim.mpc import Plan, advanced


@dataclass
class CoordinatorWord:
    """The coordinator's word to one ASV at one iteration."""

    expected: np.ndarray  # [H, 3] z_i: the ASV's expected pose over k+1..k+H
    tow: np.ndarray  # [H, 3] F_i^tow in the ASV's body frame over k..k+H-1
    object_states: np.ndarray  # [H+1, 6] the object's predicted states over k..k+H
    offset: np.ndarray  # [H, 2] commanded position in the object frame over k+1..k+H


@dataclass
class AsvReply:
    """What an ASV broadcasts after an iteration."""

    prediction: Plan  # its predicted states and inputs
    scaled_dual: np.ndarray  # [H, 3] u_i = lambda_i / rho
    residuals: Residuals | None  # the ASV's own, of the word just received (None at the first iteration)
    stand_in: bool = False  # not the ASV's: the coordinator's guess for a missing reply


def shifted_word(word: CoordinatorWord, steps: int) -> CoordinatorWord:
    """``word`` as it stands ``steps`` steps later, without a new one (the last rows held)."""
    if steps <= 0:
        return word
    return CoordinatorWord(
        expected=advanced(word.expected, steps),
        tow=advanced(word.tow, steps),
        object_states=advanced(word.object_states, steps),
        offset=advanced(word.offset, steps),
    )


def positions_ahead(positions: np.ndarray) -> np.ndarray:
    """Another ASV's positions over the next step's horizon, l = 1..H [H, 2], from its plan
    of this step over k..k+H [H+1, 2] (the last position held)."""
    return advanced(positions, 1)[1:]


def stand_in(last: AsvReply, steps: int = 0) -> AsvReply:
    """A missing ASV's reply: its last broadcast prediction, shifted by ``steps`` samples.

    The ASV is assumed to follow the prediction it broadcast (paper, Section 4.2), so it
    does not hold up the stopping rule: the coordinator takes its residuals as zero.
    """
    states, inputs = last.prediction.states, last.prediction.inputs
    if steps:
        states = advanced(states, steps)
        inputs = advanced(inputs, steps, np.zeros(3))
        dual = np.zeros_like(last.scaled_dual)
    else:
        states, inputs, dual = states.copy(), inputs.copy(), last.scaled_dual
    return AsvReply(Plan(states=states, inputs=inputs, slack=np.zeros(0)), dual.copy(), Residuals(0.0, 0.0, 0.0, 0.0), stand_in=True)
