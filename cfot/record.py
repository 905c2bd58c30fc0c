"""What a run records, step by step, into results.npz's arrays (shared by every way of running)."""

from __future__ import annotations

import numpy as np

from cfot.plant.simulator import PlantStep
from cfot.summary import body_offsets
from cfot.world import World


class Recorder:
    def __init__(self, w: World, object_state: np.ndarray, asv_states: np.ndarray, offsets: np.ndarray) -> None:
        self.world = w
        self.t = [0.0]
        self.obj = [np.array(object_state, float)]
        self.asv = [np.array(asv_states, float)]
        self.offsets = [np.array(offsets, float)]
        self.tau, self.tow, self.object_tau = [], [], []
        self.tension, self.span, self.angle = [], [], []
        self.iterations, self.seconds, self.reused = [], [], []

    def step(
        self,
        time: float,
        plant: PlantStep,
        tau: np.ndarray,
        tow: np.ndarray,
        tension: np.ndarray,
        span: np.ndarray,
        angle: np.ndarray,
        offsets_next: np.ndarray,
        iterations: int,
        seconds: float,
        reused: np.ndarray | None = None,
    ) -> None:
        """One step: the plant's outcome at ``time`` and what was commanded and negotiated for it.

        With a coupled plant the lines' tensions and spans are the plant's (what the
        lines really did) and the angles follow the ASVs' actual positions.
        """
        self.t.append(time)
        self.obj.append(plant.object_state.copy())
        self.asv.append(plant.asv_states.copy())
        self.tau.append(np.array(tau, float))
        self.tow.append(np.array(tow, float))
        self.object_tau.append(plant.object_force.copy())
        if plant.tension is not None:
            self.tension.append(plant.tension)
            self.span.append(plant.span)
            positions = body_offsets(plant.object_state[None], plant.asv_states[:, None])[:, 0]  # [N, 2]
            self.angle.append(self.world.geometry.angles(positions))
        else:
            self.tension.append(np.array(tension, float))
            self.span.append(np.array(span, float))
            self.angle.append(np.array(angle, float))
        self.offsets.append(np.array(offsets_next, float))
        self.iterations.append(int(iterations))
        self.seconds.append(float(seconds))
        if reused is not None:
            self.reused.append(np.array(reused, float))

    def results(self, reached: bool, damping: str) -> dict[str, np.ndarray]:
        sc = self.world.scenario
        K = len(self.iterations)
        M = self.world.geometry.n_lines
        times = np.array(self.t)
        out = {
            "t": times,
            "object_state": np.array(self.obj),
            "asv_state": np.array(self.asv).transpose(1, 0, 2),
            "asv_tau": np.array(self.tau).reshape(K, -1, 3).transpose(1, 0, 2),
            "asv_tow": np.array(self.tow).reshape(K, -1, 3).transpose(1, 0, 2),
            "object_tau": np.array(self.object_tau).reshape(K, 3),
            "towline_tension": np.array(self.tension).reshape(K, M),
            "towline_span": np.array(self.span).reshape(K, M),
            "towline_angle": np.array(self.angle).reshape(K, M),
            "formation_offset": np.array(self.offsets).transpose(1, 0, 2),
            "admm_iterations": np.array(self.iterations, dtype=int),
            "step_seconds": np.array(self.seconds),
            "reference": self.world.reference.position.copy(),
            "static_obstacles": sc.static_array(),
            "moving_obstacles": sc.moving_positions(times) if sc.moving_obstacles else np.zeros((0, K + 1, 2)),
            "moving_obstacle_radii": np.array([m.radius for m in sc.moving_obstacles]),
            "damping": np.array(damping),
            "reached_goal": np.array(reached),
        }
        if self.reused:
            out["reused_predictions"] = np.array(self.reused).reshape(K, -1)
        return out
