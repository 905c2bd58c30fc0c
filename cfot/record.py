"""What a run records, step by step, into results.npz's arrays (shared by every way of running).

``cfot simulate`` and the plant of ``cfot run`` record through the same Recorder, so
that both write the same arrays: the trajectory, what was commanded and negotiated,
the residual history of the step that took the most iterations, and whether the run
is complete (a run stopped early is written too, with ``complete`` false and
``stop_reason`` saying why).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import msgpack
import numpy as np

from cfot.plant.simulator import PlantStep
from cfot.summary import body_offsets
from cfot.world import World

#: The file beside results.npz that a plant appends each step to while it runs (``replay_journal``).
JOURNAL = "results.journal"

#: Starts each line of progress the plant process writes on its standard output (``--progress``).
PROGRESS_PREFIX = "cfot-progress "


@dataclass(frozen=True)
class Progress:
    """How far a run is, after one of its steps: what a progress bar shows."""

    step: int  # the step just done, 0-based
    fraction: float  # of the reference done, 0..1
    iterations: int  # ADMM iterations of that step
    step_seconds: float  # wall time of its negotiation
    reused: int  # predictions that stood in for missing ones in that step
    time: float = 0.0  # s, the simulated time at the step's end


class Recorder:
    """The run's records, step by step; with a ``journal`` (a binary file open for writing)
    each step is also appended to it and flushed, so that a crash loses at most the step
    in progress (``replay_journal`` reads it back)."""

    def __init__(self, w: World, object_state: np.ndarray, asv_states: np.ndarray, offsets: np.ndarray, journal: BinaryIO | None = None) -> None:
        self.world = w
        self._journal = journal
        self._write({"start": [_plain(object_state), _plain(asv_states), _plain(offsets)]})
        self.t = [0.0]
        self.obj = [np.array(object_state, float)]
        self.asv = [np.array(asv_states, float)]
        self.offsets = [np.array(offsets, float)]
        self.tau, self.tow, self.object_tau = [], [], []
        self.tension, self.span, self.angle = [], [], []
        self.tension_peak, self.snaps = [], []  # the coupled plant's: each line's largest tension and snap loads, per sample
        self.iterations, self.seconds, self.reused = [], [], []
        self.autopilot: list[np.ndarray] = []  # per step, per ASV: whether its autopilot drove it (no command from its agent)
        self.hardest: tuple[int, tuple[np.ndarray, ...]] | None = None  # (iterations, residual history) of the hardest step
        self.hardest_step = -1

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
        residuals: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
        autopilot: np.ndarray | None = None,
    ) -> None:
        """One step: the plant's outcome at ``time`` and what was commanded and negotiated for it.

        With a coupled plant the lines' tensions and spans are the plant's (what the
        lines really did) and the angles follow the ASVs' actual positions. ``reused``
        [N]: the iterations in which each ASV's last prediction stood in for a missing
        one (zeros if not given); ``residuals``: the step's history per iteration (the
        largest primal and dual residual of the ASVs, the smallest tolerances), kept
        for the step with the most iterations (the first of them); ``autopilot`` [N]: which ASVs
        their own autopilots drove over the step, their agents' commands missing (none if not given).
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
            if plant.tension_peak is not None:
                self.tension_peak.append(np.array(plant.tension_peak, float))
                self.snaps.append(np.array(plant.snaps, int))
        else:
            self.tension.append(np.array(tension, float))
            self.span.append(np.array(span, float))
            self.angle.append(np.array(angle, float))
        self.offsets.append(np.array(offsets_next, float))
        self.iterations.append(int(iterations))
        self.seconds.append(float(seconds))
        self.reused.append(np.zeros(len(plant.asv_states)) if reused is None else np.array(reused, float))
        self.autopilot.append(np.zeros(len(plant.asv_states), bool) if autopilot is None else np.array(autopilot, bool))
        self._write({"step": [
            time, _plain(plant.object_state), _plain(plant.asv_states), _plain(plant.object_force), _plain(plant.tension), _plain(plant.span),
            _plain(tau), _plain(tow), _plain(tension), _plain(span), _plain(angle), _plain(offsets_next), int(iterations), float(seconds),
            _plain(self.reused[-1]), None if residuals is None else [_plain(r) for r in residuals],
            _plain(plant.tension_peak), _plain(plant.snaps), self.autopilot[-1].tolist(),
        ]})
        if residuals is not None and len(residuals[0]) and (self.hardest is None or int(iterations) > self.hardest[0]):
            self.hardest = (int(iterations), tuple(np.array(r, float) for r in residuals))
            self.hardest_step = len(self.iterations) - 1

    def _write(self, record: dict) -> None:
        if self._journal is not None:
            self._journal.write(msgpack.packb(record))
            self._journal.flush()

    @property
    def steps(self) -> int:
        """The steps recorded."""
        return len(self.iterations)

    def results(self, reached: bool, damping: str, stop_reason: str = "", gone: str = "") -> dict[str, np.ndarray]:
        """The arrays of results.npz; ``stop_reason`` (not empty): the run was stopped before its end;
        ``gone`` (not empty): why the transport was stopped short of the goal (a participant gone too long)."""
        sc = self.world.scenario
        held = self.world.passage.held_reason
        K = len(self.iterations)
        M = self.world.geometry.n_lines
        N = self.world.geometry.n_asv  # given, not inferred: a run stopped before its first step has no rows to infer it from
        times = np.array(self.t)
        out = {
            "t": times,
            "object_state": np.array(self.obj),
            "asv_state": np.array(self.asv).transpose(1, 0, 2),
            "asv_tau": np.array(self.tau).reshape(K, N, 3).transpose(1, 0, 2),
            "asv_tow": np.array(self.tow).reshape(K, N, 3).transpose(1, 0, 2),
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
            "reached_goal": np.array(reached and not held),
        }
        if held and reached:  # at rest where the passage holds, short of the goal
            out["held_reason"] = np.array(held)
        elif gone:  # stopped where a participant was gone too long
            out["held_reason"] = np.array(gone)
        passage = self.world.passage
        notes = [f"the route taken round {owners}" for owners in passage.rerouted]
        notes += [f"a refuge for traffic through the start area at {passage.refuge}"] if passage.refuge else []
        notes += ([f"detours for {', '.join(passage.detours)}"] if passage.detours else []) + passage.give_way + passage.unresolved
        out["passage_notes"] = np.array("; ".join(notes))
        out["reused_predictions"] = np.array(self.reused).reshape(K, N)
        if self.tension_peak and len(self.tension_peak) == K:
            out["towline_tension_peak"] = np.array(self.tension_peak).reshape(K, M)
            out["towline_snaps"] = np.array(self.snaps, int).reshape(K, M)
        out["autopilot"] = np.array(self.autopilot, bool).reshape(K, N)
        out["complete"] = np.array(not stop_reason)
        out["stop_reason"] = np.array(stop_reason)
        if self.hardest is not None:
            primal, dual, primal_tol, dual_tol = self.hardest[1]
            out["residual_history_step"] = np.array(self.hardest_step)
            out["residual_history_primal"] = primal
            out["residual_history_dual"] = dual
            out["primal_tolerance"] = primal_tol
            out["dual_tolerance"] = dual_tol
        return out


def _plain(value):
    """An array as nested lists of floats, for the journal (None stays None)."""
    return None if value is None else np.asarray(value, float).tolist()


def replay_journal(w: World, path: Path) -> Recorder:
    """The Recorder a journal was written by, as far as it got (a record cut short by a crash is skipped)."""
    unpacker = msgpack.Unpacker(raw=False)
    with open(path, "rb") as f:
        unpacker.feed(f.read())
    recorder = None
    try:
        for record in unpacker:
            if "start" in record:
                recorder = Recorder(w, *(np.array(a) for a in record["start"]))
            elif recorder is not None and "step" in record:
                time, obj, asvs, force, tension_p, span_p, tau, tow, tension, span, angle, offsets, iterations, seconds, reused, residuals, peak, snaps, *rest = record["step"]
                arr = lambda v: None if v is None else np.array(v, float)  # noqa: E731
                plant = PlantStep(arr(obj), arr(asvs), arr(force), arr(tension_p), arr(span_p), arr(peak), None if snaps is None else np.array(snaps, int))
                recorder.step(time, plant, arr(tau), arr(tow), arr(tension), arr(span), arr(angle), arr(offsets), iterations, seconds,
                              arr(reused), None if residuals is None else tuple(arr(r) for r in residuals), np.array(rest[0], bool) if rest else None)
    except (ValueError, msgpack.UnpackException):  # the last record, cut short
        pass
    if recorder is None:
        raise ValueError(f"{path}: no start record: not a journal of a run")
    return recorder


def residual_history(per_iteration) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A step's residuals per iteration, per ASV (``StepRecord.residuals``) as the four arrays
    a run records: the largest primal and dual residual, the smallest primal and dual tolerance."""
    return (
        np.array([max(r.primal for r in it) for it in per_iteration], float),
        np.array([max(r.dual for r in it) for it in per_iteration], float),
        np.array([min(r.primal_tolerance for r in it) for it in per_iteration], float),
        np.array([min(r.dual_tolerance for r in it) for it in per_iteration], float),
    )
