"""The coupled plant: elastic catenary lines between the real vessel positions, integrated
with the hulls by LSODA; its accuracy, its energy, the onboard tension loop and snap loads."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.integrate import quad

from cfot.config import load_config
from cfot.plant.catenary import MODEL_SCALE, ScalarTension
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.simulator import CoupledPlant, CoupledSettings
from cfot.plant.snap_loads import SnapCounter
from cfot.plant.tension_loop import TensionLoopSettings
from cfot.plant.vessel import CYBERSHIP_II, Hull, froude_scaled
from cfot.world import build_world, initial_states, lead_line, rest_offsets

DAMPING_FIELDS = [f.name for f in dataclasses.fields(CYBERSHIP_II) if f.name[:2] in ("X_", "Y_", "N_") and "dot" not in f.name]
UNDAMPED = dataclasses.replace(CYBERSHIP_II, **{name: 0.0 for name in DAMPING_FIELDS})
GEOMETRY = TowGeometry()


def plant(params=CYBERSHIP_II, rtol: float = 1e-8, damping: float = 320.0) -> CoupledPlant:
    return CoupledPlant(
        DiscreteModel(Hull(froude_scaled(params, 2.0, "object")), 1.0),
        DiscreteModel(Hull(params), 1.0),
        GEOMETRY,
        MODEL_SCALE,
        lead_line(GEOMETRY, MODEL_SCALE),
        CoupledSettings(rtol=rtol),
        TensionLoopSettings(damping=damping),
    )


def start():
    w = build_world(load_config("rotterdam", "towline", "coupled"))
    return initial_states(w, rest_offsets(w))


def test_the_scalar_tension_solves_the_catenary_as_the_array_one_does():
    """ScalarTension (the integrator's) and Catenary.tension_and_slope agree from a slack to a stretched line."""
    spans = np.concatenate([np.geomspace(1e-9, 0.7, 200), np.linspace(0.7, 0.8, 400), [1.5, 10.0]])
    tension, slope = MODEL_SCALE.tension_and_slope(spans)
    scalar = np.array([ScalarTension(MODEL_SCALE)(s) for s in spans])
    np.testing.assert_allclose(scalar[:, 0], tension, rtol=1e-9)
    np.testing.assert_allclose(scalar[:, 1], slope, rtol=1e-9)
    assert ScalarTension(MODEL_SCALE)(0.0) == (0.0, 0.0)


def tow(plant_: CoupledPlant, seconds: int, kick: float = 0.0):
    """The formation from rest, the ASVs pulling (the side ones outwards, 2 N more after 3 s), for ``seconds``."""
    obj, asvs = start()
    if kick:
        asvs[0, :2] += kick * np.array([np.cos(obj[2] + np.pi / 2), np.sin(obj[2] + np.pi / 2)])  # ASV 1 out to starboard
    tau = np.zeros((3, 3))
    pull = np.array([[3.0, 3.0, 0.0], [3.0, -3.0, 0.0], [5.0, 0.0, 0.0]])
    out = []
    for k in range(seconds):
        step = plant_.step(obj, asvs, np.zeros(3), tau, pull + (k >= 3) * np.array([[0, 2.0, 0], [0, -2.0, 0], [0, 0, 0]]))
        obj, asvs = step.object_state, step.asv_states
        out.append((obj, asvs, step))
    return out


def test_tightening_the_tolerance_changes_the_trajectory_by_less_than_a_tenth_of_a_millimetre():
    """Six seconds of towing with a jerk on the lines, at the default tolerance and at one a hundred times tighter."""
    default, tight = tow(plant(rtol=1e-8), 6, kick=0.01), tow(plant(rtol=1e-10), 6, kick=0.01)
    gap = max(max(np.abs(a[0][:2] - b[0][:2]).max(), np.abs(a[1][:, :2] - b[1][:, :2]).max()) for a, b in zip(default, tight))
    assert gap < 1e-4, gap
    assert max(np.abs(a[2].tension - b[2].tension).max() for a, b in zip(default, tight)) < 0.05


def line_energy(line, span: float) -> float:
    """U(D) = integral of T dD from 0 = T D - integral of D(T) dT from 0 to T(D) (by parts)."""
    t = line.tension(span)
    return t * span - quad(lambda x: line.span(x), 0.0, t, epsabs=1e-14, epsrel=1e-13, limit=200)[0]


def energy(p: CoupledPlant, obj: np.ndarray, asvs: np.ndarray) -> float:
    kinetic = p.object_model.hull.kinetic_energy(obj[3:]) + sum(p.asv_model.hull.kinetic_energy(a[3:]) for a in asvs)
    _, span, _, _ = p.line_forces(obj, asvs)
    return kinetic + sum(line_energy(line, float(s)) for line, s in zip(p.lines, span))


def test_without_damping_the_hulls_and_their_lines_conserve_energy_to_the_integrators_tolerance():
    """No hull damping, no onboard loop, no current, no thrust: the kinetic energy of the
    hulls plus the elastic energy of the lines stays what it was, and the drift shrinks as
    the tolerance tightens (the ASVs start 2 cm outwards, their lines stretched, and moving)."""
    drifts = []
    for rtol in (1e-6, 1e-9):
        p = plant(UNDAMPED, rtol=rtol, damping=0.0)
        obj, asvs = start()
        for a, sign in zip(asvs, (1, -1, 0)):
            a[:2] += 0.02 * sign * np.array([np.cos(obj[2] + np.pi / 2), np.sin(obj[2] + np.pi / 2)])
            a[3:5] = [0.05, 0.02]
        asvs[2, :2] += 0.006 * np.array([np.cos(obj[2]), np.sin(obj[2])])
        e0 = energy(p, obj, asvs)
        worst = peak = 0.0
        for _ in range(4):
            step = p.step(obj, asvs, np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3)))
            obj, asvs = step.object_state, step.asv_states
            worst = max(worst, abs(energy(p, obj, asvs) - e0) / e0)
            peak = max(peak, step.tension_peak.max())
        assert peak > 3.0, "the lines were stretched: energy went through them"
        drifts.append(worst)
    assert drifts[1] < 1e-6, drifts
    assert drifts[1] < drifts[0] / 10, drifts


def test_the_onboard_loop_damps_the_asv_on_its_line():
    """A side ASV let go 1 cm beyond its line's rest span rings at ~0.85 s with its hull's
    damping alone; with the loop (320 N s/m) its tension settles within a few seconds."""
    ringing = []
    for damping in (0.0, 320.0):
        out = tow(plant(damping=damping), 10, kick=0.0)
        tensions = np.array([s.tension_peak[0] - s.tension[0] for _, _, s in out[5:]])  # a line's swing within a sample
        ringing.append(tensions.max())
    assert ringing[1] < 0.1 * ringing[0], ringing


def test_a_line_that_goes_slack_and_taut_again_is_a_snap_load():
    counter = SnapCounter(np.array([0.01, 0.01]))
    assert list(counter.observe(np.array([[2.0, 2.0], [0.5, 0.005], [0.5, 3.0]]))) == [0, 1]
    assert list(counter.observe(np.array([[0.001, 4.0], [0.9, 4.0], [1.2, 0.0]]))) == [1, 0]
    assert list(counter.count) == [1, 1]


def test_the_tension_figure_shows_each_lines_peaks_and_snap_loads():
    """fig12 draws the coupled plant's peaks within each sample and marks the snap loads, naming their count per line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfot.figures import draw_figure
    from tests.test_figures import synthetic_run

    run = synthetic_run()
    K, M = run["towline_tension"].shape
    run["towline_tension_peak"] = run["towline_tension"] + 1.0
    snaps = np.zeros((K, M), int)
    snaps[[4, 9], 3] = 1
    run["towline_snaps"] = snaps
    fig = draw_figure(run, "fig12_towline_tension.png")
    labels = [t.get_text() for ax in fig.axes for legend in [ax.get_legend()] if legend for t in legend.get_texts()]
    plt.close(fig)
    assert any("2 snap loads" in label for label in labels), labels
