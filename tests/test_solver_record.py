"""A failed solve never ends a run: it falls back to the shifted previous plan, and each one is recorded
per step (which participant, which step and iteration, why) in results.npz and summary.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.optim.mpc import HorizonQP
from cfot.optim.qp import SolverError
from cfot.plant.scenario import parse_scenario
from cfot.simulation import build, run
from cfot.solver_record import SUFFIX, SolverFaults, as_arrays, of_results, read_records, summary_of
from cfot.summary import summarise

SHORT = {"name": "short", "dt": 1.0, "speed": 0.4, "waypoints": [[0.0, 0.0], [5.0, 0.0]]}
AGENT_FAILS = {3, 4}  # steps in which agent/2's QP fails at every solve
COORDINATOR_FAILS = {6}  # a step in which the object QP fails at every solve


def test_an_injected_solver_failure_is_replaced_by_the_shifted_plan_and_recorded_per_step(monkeypatch):
    sim = build(config_from_scenario(parse_scenario(SHORT, "short")))
    step = {"k": -1}
    begin = sim.coordinator.begin

    def counting_begin(time, *args):
        step["k"] = int(round(time / sim.world.scenario.dt))
        return begin(time, *args)

    solve_qp = HorizonQP.solve

    def failing_qp(self, *args, **kwargs):
        if self is sim.asvs[1]._qp and step["k"] in AGENT_FAILS:
            raise SolverError("injected: DAQP found the problem infeasible", None, -1)
        return solve_qp(self, *args, **kwargs)

    solve_object = sim.coordinator.controller.solve

    def failing_object(targets):
        if step["k"] in COORDINATOR_FAILS:
            raise SolverError("injected: the object QP is infeasible", None, -1)
        return solve_object(targets)

    monkeypatch.setattr(sim.coordinator, "begin", counting_begin)
    monkeypatch.setattr(HorizonQP, "solve", failing_qp)
    monkeypatch.setattr(sim.coordinator.controller, "solve", failing_object)
    results = run(sim)

    # The run went on past the failures, every state finite, to the goal.
    assert results["admm_iterations"].shape[0] > max(AGENT_FAILS | COORDINATOR_FAILS) + 5
    assert np.isfinite(results["asv_state"]).all() and bool(results["reached_goal"])
    faults = of_results(results)
    by_step = {(f.participant, f.step) for f in faults}
    assert by_step == {("agent/2", k) for k in AGENT_FAILS} | {("coordinator", k) for k in COORDINATOR_FAILS}
    # One record per failed solve, with the iteration it failed in and the solver's reason.
    agent = [f for f in faults if f.participant == "agent/2"]
    iterations = results["admm_iterations"]
    for k in AGENT_FAILS:  # every solve of the step: the opening and one per further iteration
        assert sorted(f.iteration for f in agent if f.step == k) == list(range(iterations[k]))
    assert all("the QP failed" in f.reason and "infeasible" in f.reason for f in agent)
    assert sim.asvs[1].solver_faults == len(agent) and sim.coordinator.solver_faults == len(faults) - len(agent)
    summary = summarise(results, np.array(SHORT["waypoints"]))
    assert summary["solver_faults"]["by_participant"] == {"agent/2": len(agent), "coordinator": len(faults) - len(agent)}
    assert summary["solver_faults"]["steps"] == sorted(AGENT_FAILS | COORDINATOR_FAILS)
    assert summary["solver_faults"]["by_reason"] == {"the QP failed": len(agent), "the object QP failed": len(faults) - len(agent)}


def test_each_process_appends_its_faults_flushed_and_the_run_reads_them_back_in_order(tmp_path):
    with SolverFaults("agent/2", tmp_path) as agent, SolverFaults("coordinator", tmp_path) as coordinator:
        agent.add(7, 2, "the QP failed (infeasible)")
        coordinator.add(7, 1, "the allocation failed (no solution)")
        # Flushed as it happens: readable while the process still runs (a crash loses nothing written).
        assert [f.step for f in read_records(tmp_path)] == [7, 7]
        agent.add(3, 0, "the tracking seed is not finite")
    with open(tmp_path / f"agent2{SUFFIX}", "a") as f:
        f.write('{"participant": "agent/2", "step": 9, "iter')  # a line cut short by a SIGKILL
    faults = read_records(tmp_path)
    assert [(f.participant, f.step, f.iteration) for f in faults] == [("agent/2", 3, 0), ("agent/2", 7, 2), ("coordinator", 7, 1)]
    arrays = as_arrays(faults)
    np.savez(tmp_path / "r.npz", **arrays)
    back = of_results(dict(np.load(tmp_path / "r.npz")))
    assert back == faults
    assert json.loads(json.dumps(summary_of(back)))["total"] == 3


@pytest.mark.parametrize("bad", ["not json", '{"step": 1}', '{"participant": "agent/1", "step": "x", "iteration": 0, "reason": ""}'])
def test_a_line_that_is_not_a_record_is_skipped(tmp_path, bad):
    (tmp_path / f"agent1{SUFFIX}").write_text(bad + "\n" + '{"participant": "agent/1", "step": 2, "iteration": 0, "reason": "r"}\n')
    assert [(f.step, f.reason) for f in read_records(tmp_path)] == [(2, "r")]
