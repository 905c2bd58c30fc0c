"""The journal a plant appends every step to gives back, after a crash, exactly what the
run had recorded: the same arrays results.npz would have held for those steps."""

from __future__ import annotations

import numpy as np

from cfot.config import load_config
from cfot.optim.exchange import positions_ahead
from cfot.record import Recorder, replay_journal, residual_history
from cfot.simulation import build, initial_states, negotiate, open_step


def test_a_journal_replays_to_the_same_results_and_survives_a_cut_record(tmp_path):
    sim = build(load_config("rotterdam", "towline", "coupled"))  # tensions and spans from the plant
    obj, asvs, offsets = initial_states(sim)
    path = tmp_path / "results.journal"
    with open(path, "wb") as journal:
        recorder = Recorder(sim.world, obj, asvs, offsets, journal)
        others = [None] * len(asvs)
        for k in range(4):
            words = negotiate(sim, open_step(sim, k * 1.0, obj, asvs, others))
            record = sim.coordinator.finish()
            commands = [asv.command(words[i]) for i, asv in enumerate(sim.asvs)]
            others = [positions_ahead(asv.prediction.states[:, :2]) for asv in sim.asvs]
            tau, tow = np.array([c[0] for c in commands]), np.array([c[1] for c in commands])
            step = sim.plant.step(obj, asvs, record.object_force, tau, tow)
            obj, asvs = step.object_state, step.asv_states
            recorder.step((k + 1) * 1.0, step, tau, tow, record.tension, record.span, record.angle, record.offsets_next,
                          record.iterations, 0.01, np.array([0.0, 1.0, 0.0]), residual_history(record.residuals))
    expected = recorder.results(False, "linear", "stopped")
    replayed = replay_journal(sim.world, path).results(False, "linear", "stopped")
    assert set(replayed) == set(expected)
    for key in expected:
        np.testing.assert_array_equal(replayed[key], expected[key], err_msg=key)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 7])  # the last step cut short, as by a crash mid-write
    assert replay_journal(sim.world, path).steps == 3


def test_a_run_that_died_before_its_first_step_is_reported_in_a_line(tmp_path, capsys):
    """A journal with no step (a participant died at start-up): `cfot run` says so, not a traceback."""
    import argparse

    from cfot.cli import _report_partial
    from cfot.record import JOURNAL

    sim = build(load_config("rotterdam"))
    obj, asvs, offsets = initial_states(sim)
    with open(tmp_path / JOURNAL, "wb") as journal:
        Recorder(sim.world, obj, asvs, offsets, journal)
    _report_partial(tmp_path / "results.npz", sim.config, tmp_path, argparse.Namespace(no_figures=True))
    assert "nothing was recorded" in capsys.readouterr().err
    assert not (tmp_path / "results.npz").exists()


def test_a_run_stopped_before_its_first_step_has_results_of_no_step():
    """The plant stopping at step 0 (not everyone joined) writes results.npz of the start alone: every
    per-step array has no row, and the ASVs' arrays keep their shape (seen in CI: a ValueError instead,
    reshaping no rows into an ASV count it inferred from them)."""
    sim = build(load_config("rotterdam"))
    obj, asvs, offsets = initial_states(sim)
    results = Recorder(sim.world, obj, asvs, offsets).results(False, "linear", "not every participant joined")
    n = len(asvs)
    assert results["admm_iterations"].shape == (0,) and results["object_state"].shape == (1, 6)
    assert results["asv_tau"].shape == (n, 0, 3) and results["asv_tow"].shape == (n, 0, 3)
    assert results["reused_predictions"].shape == (0, n) and results["autopilot"].shape == (0, n)
    assert not bool(results["complete"])
