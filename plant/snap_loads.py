"""Snap loads: a towline that goes slack and then taut again.

A slack line that is jerked taut takes its load as an impact instead of through its sag,
the classic towline failure (DNV-RP-H103, "Modelling and Analysis of Marine Operations",
2011, sec. 4.7: snap forces "shall as far as possible be avoided"; they occur where a
line's tension falls to zero and recovers). The paper's line is nearly weightless
(w L = 0.009 N at model scale), so its working tensions (1-9 N) and its slack state are
far apart and the count does not hang on the thresholds' exact values:

* slack: the horizontal tension below the line's own weight, T < w L; its sag is then
  more than an eighth of its span (sag = w D^2 / (8 T) for a taut catenary);
* taut again: T >= ``taut_tension`` (1 N, the lower end of the working tensions, where a
  paper's line is straight and stretched: span > L).

A line counts one snap load each time it is taut again after being slack. The start at
rest (0.022 N on the side lines at 0.755 m, more than their weight) is not slack.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SnapCounter:
    """The slack state of each line, carried from sample to sample, and the snaps counted."""

    slack_tension: np.ndarray  # [M] N: below this a line is slack (its weight w L)
    taut_tension: float = 1.0  # N: at or above this a slack line is taut again
    slack: np.ndarray = field(init=False)  # [M] bool
    count: np.ndarray = field(init=False)  # [M] snaps so far

    def __post_init__(self) -> None:
        self.slack_tension = np.asarray(self.slack_tension, float)
        self.slack = np.zeros(self.slack_tension.shape, bool)
        self.count = np.zeros(self.slack_tension.shape, int)

    def observe(self, tensions: np.ndarray) -> np.ndarray:
        """Tensions [S, M] sampled in time order over one plant sample; the snaps of each line in it [M]."""
        snaps = np.zeros_like(self.count)
        for row in np.asarray(tensions, float):
            retaut = self.slack & (row >= self.taut_tension)
            snaps += retaut
            self.slack = (self.slack & ~retaut) | (row < self.slack_tension)
        self.count += snaps
        return snaps
