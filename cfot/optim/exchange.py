"""What the coordinator and the ASVs tell each other during a negotiation (plain data).

In one process these objects are handed over directly; across processes the protocol
package carries the same fields (``protocol.messages``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.optim.admm import Residuals
from cfot.optim.mpc import Plan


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
    residuals: Residuals | None  # of the word just received (None at the first iteration)
