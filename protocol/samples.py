"""Valid example payloads and messages of every kind, for tests and demonstrations.

The numbers are random (seeded) rather than physical: these exercise the wire layer,
not the controllers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.protocol.messages import (
    Action,
    AsvCommand,
    AsvPrediction,
    CoordinatorPlan,
    Heartbeat,
    Kind,
    Message,
    ObjectCommand,
    Payload,
    PlantState,
    Role,
    StepControl,
)


@dataclass(frozen=True)
class SampleSizes:
    """The symbolic dimensions of the samples."""

    asvs: int = 3
    """N, number of ASVs."""
    horizon: int = 10
    """H, prediction horizon in steps."""
    towlines: int = 5
    """M, number of towlines."""
    obstacles: int = 1
    """Q, number of moving obstacles."""


SENDERS: dict[Kind, str] = {
    Kind.PLANT_STATE: "plant",
    Kind.ASV_PREDICTION: "agent/2",
    Kind.COORDINATOR_PLAN: "coordinator",
    Kind.ASV_COMMAND: "agent/2",
    Kind.OBJECT_COMMAND: "coordinator",
    Kind.STEP_CONTROL: "coordinator",
    Kind.HEARTBEAT: "agent/2",
}
"""Who sends each sample (agents' samples come from ASV 2)."""


def sample_payloads(sizes: SampleSizes = SampleSizes(), seed: int = 0) -> dict[Kind, Payload]:
    """One valid payload of each kind."""
    rng = np.random.default_rng(seed)
    n, h, m, q = sizes.asvs, sizes.horizon, sizes.towlines, sizes.obstacles
    return {
        Kind.PLANT_STATE: PlantState(
            time=12.0,
            object_state=rng.normal(size=6),
            asv_states=rng.normal(size=(n, 6)),
            obstacle_positions=rng.normal(size=(q, 2)),
            done=False,
        ),
        Kind.ASV_PREDICTION: AsvPrediction(
            asv=2,
            states=rng.normal(size=(h + 1, 6)),
            inputs=rng.normal(size=(h, 3)),
            dual=rng.normal(size=(h, 3)),
            primal_residual=0.25,
            dual_residual=0.125,
            primal_tolerance=0.01,
            dual_tolerance=0.02,
            converged=False,
        ),
        Kind.COORDINATOR_PLAN: CoordinatorPlan(
            object_states=rng.normal(size=(h + 1, 6)),
            expected=rng.normal(size=(n, h, 3)),
            tow_forces=rng.normal(size=(n, h, 3)),
            formation_offsets=rng.normal(size=(n, h, 2)),
            stop=False,
        ),
        Kind.ASV_COMMAND: AsvCommand(
            asv=2, tau=rng.normal(size=3), tow=rng.normal(size=3), states=rng.normal(size=(h + 1, 6)), inputs=rng.normal(size=(h, 3))
        ),
        Kind.OBJECT_COMMAND: ObjectCommand(
            tau=rng.normal(size=3),
            forces=rng.normal(size=(h, 3)),
            towline_tension=rng.uniform(0.0, 20.0, size=m),
            towline_span=rng.uniform(0.74, 0.77, size=m),
            towline_angle=rng.uniform(-0.5, 0.5, size=m),
            formation_offsets=rng.normal(size=(n, 2)),
            iterations=2,
            step_seconds=0.03,
            reused_predictions=np.array([0.0, 1.0, 0.0][:n] + [0.0] * max(0, n - 3)),
            primal_residuals=np.array([0.4, 0.01]),
            dual_residuals=np.array([0.2, 0.005]),
            primal_tolerances=np.array([0.015, 0.015]),
            dual_tolerances=np.array([0.02, 0.02]),
        ),
        Kind.STEP_CONTROL: StepControl(action=Action.ITERATE),
        Kind.HEARTBEAT: Heartbeat(role=Role.AGENT, status="running"),
    }


def sample_messages(
    run: str = "run-1", sizes: SampleSizes = SampleSizes(), seed: int = 0
) -> dict[Kind, Message]:
    """One valid message of each kind, at step 4, iteration 2, from :data:`SENDERS`."""
    return {
        kind: Message.create(
            payload, run=run, sender=SENDERS[kind], step=4, iteration=2,
            seq=100 + int(kind), sent_at=1.7e9 + int(kind),
        )
        for kind, payload in sample_payloads(sizes, seed).items()
    }
