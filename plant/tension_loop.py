"""The onboard tension loop of a towing ASV: a damper on its towlines' tension rate.

Why. The paper's line at model scale (L = 0.76 m, EA = 920 N, ``catenary.MODEL_SCALE``)
is slack until it is straight and then a spring of EA/L = 1210 N/m. An ASV towing on it
and the object form a mass-spring pair: reduced mass (CyberShip II's 25.8 kg
in surge with added mass, against the object's 206 kg: Skjetne et al. 2004, Froude-scaled
by 2; 22.9 kg), natural frequency sqrt(1210 / 22.9) = 7.3 rad/s, a period of 0.85 s, close to the
1 s at which the MPCs act; the hull's own damping (X_u = 0.72 kg/s) gives it a damping
ratio of 0.002. The allocation's tow force, delivered as the ASV's thrust, already acts as
the spring's set point: with the ASV at the span whose tension is the allocated one, the
thrust and the line's pull cancel (``towline`` configuration). What is missing is damping.

What. Each ASV's thruster controller adds, for each of its lines j, the force

    f_j = - c_j * dT_j/dt * e_j,         c_j = damping / (EA / L_j)      (s)

along the line's direction e_j (from its tie on the object to the ASV): the tension
rising means the ASV moves away, so it is pushed back. On a taut line dT/dt = (EA/L) dD/dt
and the loop is a damper of ``damping`` N s/m on the line's stretch rate; on a slack line
dT/dt is nearly zero and the loop does nothing, leaving the ASV's motion to its MPC.

``damping`` = 320 N s/m makes the 22.9 kg, 1210 N/m pair critically damped:
320 / (2 sqrt(1210 * 22.9)) = 0.96. Critical, not the usual 0.4-0.7 of a servo (Franklin,
Powell and Emami-Naeini, "Feedback Control of Dynamic Systems", sec. 3.3), because an
underdamped line rebounds: an ASV that meets its taut line at some speed bounces back
off it with a restitution exp(-zeta pi / sqrt(1 - zeta^2)) (16 % of its speed at
zeta = 0.5), the line goes slack and is jerked taut again, a snap load each time; at
zeta ~ 1 it does not rebound. Measured on Rotterdam (towline, coupled plant): at
160 N s/m (zeta 0.49) tensions peaked at 22.9 N within a sample, 11 snap loads, an
ASV's yaw rate beyond Table 2 while giving way; at 320 N s/m 8.6 N, 2 snap loads, no
violation; at 640 N s/m about the same as 320 (README, "The coupled plant"). At 1 cm/s
of stretch it asks 3.2 N; what it asks is saturated with the MPC's thrust at Table 2.

Where. On a real vessel this loop runs on the ASV's thruster controller at the rate of
the load cell on its towing point (a tension rate needs a derivative filter over a few
samples; 50-100 Hz is usual for load cells), under the MPC, which sets the tow force once
a second. Here it is part of the vessel, so it lives in the plant (``CoupledPlant``, in
``cfot simulate``'s process and in ``cfot plant``'s), evaluated in continuous time inside
the integration with an ideal sensor (the exact dT/dt of the line model). What it asks is
added to the MPC's thrust and saturated with it at Table 2's limits. The ideal plant has
no lines, so no loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TensionLoopSettings:
    """The onboard loop's one parameter (0 switches it off)."""

    damping: float = 320.0
    """N s/m: the damping it puts on a taut line's rate of stretch (the ASV-object mode critically damped)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ValueError(f"damping must be a finite number of N s/m >= 0, got {self.damping!r}")

    def rate_gain(self, length: float, axial_stiffness: float) -> float:
        """c_j (s): N of thrust per N/s of tension rate, for a line of ``length`` m and EA ``axial_stiffness`` N."""
        return self.damping * length / axial_stiffness
