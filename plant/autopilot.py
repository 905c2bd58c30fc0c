"""An ASV's own autopilot: what its vessel does while its agent is silent.

On a real vessel the computer that runs the agent's MPC sends its thrusters a plan, and
the vessel's autopilot carries it out; if the computer reboots or its link drops, the
autopilot goes on with the last plan it was given and then holds station where that
plan ends. Here the autopilot is part of the vessel, in the plant: each command an ASV
receives carries its agent's applied plan (states and inputs over the horizon), and
while no command comes the vessel follows that plan, step by step, under feedback
(the plan's input plus time-varying LQR gains along it, heading error wrapped), then
holds its last pose at rest (the same feedback about the pose, at zero velocity).

Its vessel is tied to the towed object, so while the object's pose is known (the plant
knows it; on water the towline and the object's own position fix tell it), the autopilot
keeps the vessel at its place in the formation instead (:meth:`keep_formation`): the
formation point of the object's pose now (the last commanded offset), moving with it, by
the steady force of the point's velocity plus the same feedback about it. A plan made a
few steps ago does not know what the object's plan has done since: followed open to the
object for three lost commands in a row while the object braked, an ASV ran 0.24 m out
of formation and, recovering, touched the object's hull (Rotterdam, --drop 0.2, measured).

Plain data in, plain data out; the plant process calls it for each ASV whose command
is missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.plant.discrete import DiscreteModel, Linearisation, tracking_gains

HOLD_HORIZON = 60  # steps of the Riccati recursion whose first gain holds station (converged by then)


@dataclass(frozen=True)
class AutopilotSettings:
    """The autopilot's feedback: Bryson scales of the error it tolerates and of the thrust it uses."""

    pose_scale: tuple[float, float, float] = (0.25, 0.25, 0.2)  # m, m, rad
    velocity_scale: tuple[float, float, float] = (0.2, 0.2, 0.2)  # m/s, m/s, rad/s
    force_scale: tuple[float, float, float] = (5.0, 5.0, 1.0)  # N, N, N m: gentle, the plan it follows may be stale

    def state_weight(self) -> np.ndarray:
        return 1.0 / np.concatenate([self.pose_scale, self.velocity_scale]) ** 2

    def input_weight(self) -> np.ndarray:
        return 1.0 / np.asarray(self.force_scale, float) ** 2


class Autopilot:
    """One vessel's autopilot: the last plan it was given, and how far along it the vessel is."""

    def __init__(self, model: DiscreteModel, settings: AutopilotSettings = AutopilotSettings()) -> None:
        self.model = model
        self.settings = settings
        self._states: np.ndarray | None = None  # [H+1, 6] the plan, from the step it was given
        self._inputs: np.ndarray | None = None  # [H, 3]
        self._gains: np.ndarray | None = None  # [H, 3, 6] along the plan, computed when first needed
        self._hold_gain: np.ndarray | None = None  # [3, 6] about the plan's last pose at rest
        self.elapsed = 0  # steps since the plan was given

    @property
    def engaged(self) -> bool:
        """Whether it has a plan to follow."""
        return self._states is not None

    def give(self, states: np.ndarray, inputs: np.ndarray, elapsed: int = 0) -> None:
        """A new plan, applied from now (its input 0 is being applied this step); or, a plan that came
        late, ``elapsed`` steps ago (the next :meth:`input` is its input ``elapsed + 1``)."""
        if elapsed < 0:
            raise ValueError(f"a plan is given now or steps ago, not {elapsed} steps ahead")
        states, inputs = np.asarray(states, float), np.asarray(inputs, float)
        if states.ndim != 2 or states.shape[1] != 6 or inputs.shape != (states.shape[0] - 1, 3):
            raise ValueError(f"a plan is states [H+1, 6] and inputs [H, 3], got {states.shape} and {inputs.shape}")
        if not (np.isfinite(states).all() and np.isfinite(inputs).all()):
            return  # nothing sensible to follow: keep the last plan
        self._states, self._inputs = states, inputs
        self._gains = self._hold_gain = None
        self.elapsed = elapsed

    def input(self, x: np.ndarray) -> np.ndarray:
        """The own-motion input for the next step from state ``x``, the plan's agent being silent.

        Each call is one step further along the plan; beyond its end, station is held at
        its last pose. Without a plan, nothing (zero).
        """
        if self._states is None:
            return np.zeros(3)
        self.elapsed += 1
        l = self.elapsed
        H = self._inputs.shape[0]
        x = np.asarray(x, float)
        if l < H:
            if self._gains is None:
                lin = self.model.linearise(self._states[0], self._inputs)
                self._gains = tracking_gains(lin, self.settings.state_weight(), self.settings.input_weight())
            return self._inputs[l] + self._gains[l] @ _error(self._states[l], x)
        target = np.concatenate([self._states[-1, :3], np.zeros(3)])
        if self._hold_gain is None:
            self._hold_gain = self._station_gain(target)
        return self._hold_gain @ _error(target, x)

    def keep_formation(self, x: np.ndarray, object_state: np.ndarray, offset: np.ndarray, object_acceleration: np.ndarray | None = None) -> np.ndarray:
        """The own-motion input for the next step from state ``x``: to the formation point at body
        ``offset`` [x, y] of the object's state ``object_state`` [6], moving with it.

        The point's pose is the object's position plus the offset turned by its yaw, with its
        yaw; its body velocity is the object's at that point, and its acceleration the
        object's ``object_acceleration`` [u_dot, v_dot, r_dot] there (if known: the last step's
        change). One step further along the last plan, as :meth:`input` (for a plan that comes
        late after it).
        """
        obj = np.asarray(object_state, float)
        ox, oy = np.asarray(offset, float)
        c, s = np.cos(obj[2]), np.sin(obj[2])
        u, v, r = obj[3:]
        nu = np.array([u - r * oy, v + r * ox, r])
        target = np.concatenate([[obj[0] + c * ox - s * oy, obj[1] + s * ox + c * oy, obj[2]], nu])
        self.elapsed += 1
        du, dv, dr = np.zeros(3) if object_acceleration is None else np.asarray(object_acceleration, float)
        feed_forward = self.model.hull.steady_force(nu, np.array([du - dr * oy, dv + dr * ox, dr]))
        return feed_forward + self._station_gain(target, feed_forward) @ _error(target, np.asarray(x, float))

    def _station_gain(self, target: np.ndarray, tau: np.ndarray | None = None) -> np.ndarray:
        """The LQR gain about ``target`` under ``tau`` (at rest: zero), the Riccati recursion run to convergence."""
        tau = np.zeros(3) if tau is None else np.asarray(tau, float)
        _, A, B = self.model.jacobians(target, tau)
        lin = Linearisation(
            states=np.repeat(target[None], HOLD_HORIZON + 1, 0), inputs=np.repeat(tau[None], HOLD_HORIZON, 0),
            A=np.repeat(A[None], HOLD_HORIZON, 0), B=np.repeat(B[None], HOLD_HORIZON, 0),
        )  # fmt: skip
        return tracking_gains(lin, self.settings.state_weight(), self.settings.input_weight())[0]


def _error(target: np.ndarray, x: np.ndarray) -> np.ndarray:
    """target - x, the heading error wrapped to (-pi, pi]."""
    e = np.asarray(target, float) - x
    e[2] = np.arctan2(np.sin(e[2]), np.cos(e[2]))
    return e
