"""The campaign of seeded harbours: a scenario is rebuilt from its seed alone and is a valid
scenario file, the feasibility filter drops only the impossible, features and outcomes
say what happened, and a tiny campaign runs end to end through the command line."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
import math
from dataclasses import replace

import numpy as np
import pytest

from cfot.campaign.feasibility import TransportNeeds, discards
from cfot.campaign.generate import MOVING_KINDS, STATIC_KINDS, GeneratorSettings, generate, scenario_seed
from cfot.campaign.outcome import assess, features
from cfot.campaign.runner import CSV_COLUMNS, CSV_NAME, draw_kept
from cfot.campaign.toml import scenario_toml
from cfot.cli import main
from cfot.outcome import OUTCOMES, Limits
from cfot.plant.formation import TowGeometry
from cfot.plant.scenario import MovingObstacle, Scenario, StaticObstacle, load_scenario
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS

SEEDS = range(60)
NEEDS = TransportNeeds()


@pytest.fixture(scope="module")
def drawn():
    return [generate(seed) for seed in SEEDS]


# --------------------------------------------------------------------------- the generator


def test_a_seed_gives_the_same_file_every_time_and_seeds_differ(drawn):
    """The file text is a function of the seed: drawn twice, it is the same; two seeds give two files."""
    texts = [scenario_toml(d.scenario) for d in drawn]
    assert texts == [scenario_toml(generate(seed).scenario) for seed in SEEDS]
    assert len(set(texts)) == len(texts)
    assert scenario_seed(3, 17) == 300017


def test_the_written_file_reloads_to_the_same_scenario(drawn, tmp_path):
    """Every kept scenario, written and read back by load_scenario, is the scenario drawn (floats exactly)."""
    checked = 0
    for d in drawn:
        if discards(d.scenario):
            continue
        path = tmp_path / f"{d.seed}.toml"
        path.write_text(scenario_toml(d.scenario, ["a comment"]))
        loaded = load_scenario(str(path))
        assert replace(loaded, source=d.scenario.source) == d.scenario
        checked += 1
    assert checked > 40
    headed = replace(drawn[0].scenario, heading=123.25)  # the optional start heading too
    path = tmp_path / "headed.toml"
    path.write_text(scenario_toml(headed))
    assert replace(load_scenario(str(path)), source=headed.source) == headed


def test_drawn_scenarios_stay_in_their_ranges_and_cover_every_kind(drawn):
    """Routes of 2-6 waypoints, legs of 10-80 m, turns up to 150 deg, 0.2-0.6 m/s; radii and obstacle speeds in range."""
    static_kinds, moving_kinds, moving_counts = set(), set(), set()
    for d in drawn:
        sc = d.scenario
        f = features(sc)
        assert 2 <= f["n_waypoints"] <= 6
        legs = np.hypot(*np.diff(sc.waypoints_array(), axis=0).T)
        assert np.all(legs >= 10.0 - 0.02) and np.all(legs <= 80.0 + 0.02)
        assert f["max_turn_deg"] <= 150.0 + 0.1
        assert 0.2 <= sc.speed <= 0.6
        assert all(0.3 <= o.radius <= 1.5 for o in sc.static_obstacles)
        assert all(0.1 <= o.speed <= 0.5 and 0.3 <= o.radius <= 1.0 for o in sc.moving_obstacles)
        assert len(d.static_kinds) == f["n_static"] and len(d.moving_kinds) == f["n_moving"]
        static_kinds |= set(d.static_kinds)
        moving_kinds |= set(d.moving_kinds)
        moving_counts.add(f["n_moving"])
    assert static_kinds == set(STATIC_KINDS)
    assert moving_kinds == set(MOVING_KINDS)
    assert {0, 1, 2} <= moving_counts, "some scenarios must have no traffic at all, some more than one vessel"


def test_drawn_gates_are_wider_than_the_transport_needs(drawn):
    """Both obstacles of a drawn gate leave at least 0.5 m more than the transport's width between their edges."""
    gates = 0
    for d in drawn:
        # each gate appends its two obstacles one after the other
        index = [i for i, kind in enumerate(d.static_kinds) if kind == "gate"]
        for i, j in zip(index[::2], index[1::2]):
            assert j == i + 1
            a, b = d.scenario.static_obstacles[i], d.scenario.static_obstacles[j]
            gap = math.dist(a.position, b.position) - a.radius - b.radius
            assert gap >= NEEDS.gate_width + 0.5 - 0.03  # positions rounded to the centimetre
            gates += 1
    assert gates > 5


def test_bounded_legs_bound_the_route():
    short = GeneratorSettings(leg_length=(10.0, 12.0))
    for seed in range(20):
        legs = np.hypot(*np.diff(generate(seed, short).scenario.waypoints_array(), axis=0).T)
        assert np.all(legs <= 12.0 + 0.02)


# --------------------------------------------------------------------------- the filter

STRAIGHT = ((0.0, 0.0), (40.0, 0.0))  # due north, 40 m


def harbour(static=(), moving=(), waypoints=STRAIGHT) -> Scenario:
    return Scenario("hand-made", 1.0, 0.4, waypoints, tuple(StaticObstacle(p, r) for p, r in static), tuple(moving))


def reasons(scenario: Scenario) -> list[str]:
    return [d.reason for d in discards(scenario)]


def test_the_transport_width_comes_from_the_code():
    """Twice the larger of the object's safety distance and an ASV's offset plus its own: 5.02 m today."""
    side = TowGeometry().side_offset
    assert NEEDS.gate_width == pytest.approx(2 * max(OBJECT_LIMITS.safety_distance, side + ASV_LIMITS.safety_distance))


def test_a_gate_narrower_than_the_transport_is_dropped_and_a_wide_one_kept():
    r = 0.5
    narrow = NEEDS.gate_width - 0.1
    wide = NEEDS.gate_width + 0.1
    dropped = discards(harbour([((20.0, narrow / 2 + r), r), ((20.0, -narrow / 2 - r), r)]))
    assert [d.reason for d in dropped] == ["gate"]
    assert "static_obstacles[0] and [1]" in dropped[0].detail
    assert reasons(harbour([((20.0, wide / 2 + r), r), ((20.0, -wide / 2 - r), r)])) == []


def test_a_narrow_gap_beside_an_obstacle_on_the_route_is_kept():
    """An obstacle that covers the route is passed on a side; a narrow gap on the other side does not block it."""
    assert reasons(harbour([((20.0, 0.3), 0.5), ((20.0, -2.5), 0.5)])) == []


def test_an_obstacle_on_the_goal_is_dropped_and_one_just_clear_kept():
    """No point within the goal tolerance (0.5 m) of the goal is 2.51 m off the edge: dropped; 0.05 m further: kept."""
    r = 0.5
    limit = r + OBJECT_LIMITS.safety_distance - NEEDS.goal_tolerance  # centre distance at which the goal just stays reachable
    assert reasons(harbour([((40.0, limit - 0.05), r)])) == ["goal"]
    assert reasons(harbour([((40.0, limit + 0.05), r)])) == []
    parked = MovingObstacle(start=(40.0, 30.0), end=(40.5, 0.5), speed=0.3, depart=0.0, radius=0.5)
    assert reasons(harbour(moving=[parked])) == ["goal"]


def test_an_obstacle_at_an_asv_start_is_dropped():
    """Clear of the object's start disc (3.0 m > 2.51 m) but 0.49 m from the lead ASV's start (within 0.6275 m)."""
    lead = TowGeometry().constant_offsets()[2, 0]
    found = discards(harbour([((lead + 0.79, 0.0), 0.3)]))
    assert [d.reason for d in found] == ["start"] and "ASV 3" in found[0].detail
    assert reasons(harbour([((lead + 1.0, 0.0), 0.3)])) == []


def test_draw_kept_skips_the_discarded_and_counts_them():
    seeds, discarded, drawn_count = draw_kept(31, 2, GeneratorSettings(leg_length=(10.0, 10.0)))
    assert seeds == [3100000, 3100002]
    assert discarded == {"goal": 1} and drawn_count == 3


# --------------------------------------------------------------------------- features and outcomes


def test_features_of_a_hand_made_scenario():
    sc = Scenario(
        "l-bend", 1.0, 0.35, ((0.0, 0.0), (30.0, 0.0), (30.0, 40.0), (0.0, 0.0)),
        (StaticObstacle((10.0, 5.0), 0.5),),
        (MovingObstacle((0.0, 50.0), (60.0, 50.0), 0.3, 0.0, 0.6), MovingObstacle((5.0, 50.0), (60.0, 50.0), 0.3, 0.0, 0.6)),
    )
    f = features(sc)
    # legs 30, 40, 50 m; turns 90 deg, then from east (90 deg) to (-30, -40) (-126.87 deg): 143.13 deg
    assert f == {"n_waypoints": 4, "length_m": pytest.approx(120.0), "max_turn_deg": pytest.approx(180 - math.degrees(math.atan(30 / 40))),
                 "speed_mps": 0.35, "n_static": 1, "n_moving": 2}


def straight_run(obstacle_east: float, K: int = 100) -> tuple[dict, Scenario]:
    """Results of a transport in perfect formation sailing 20 m due north, at rest at the end, past a 0.5 m disc at (10, east)."""
    offsets = TowGeometry().constant_offsets()
    north = np.linspace(0.0, 20.0, K + 1)
    obj = np.zeros((K + 1, 6))
    obj[:, 0], obj[:-1, 3] = north, 0.2
    asv = np.repeat(obj[None], 3, axis=0)
    asv[:, :, :2] += offsets[:, None, :]
    results = {
        "t": np.arange(K + 1, dtype=float),
        "object_state": obj,
        "asv_state": asv,
        "asv_tau": np.zeros((3, K, 3)),
        "asv_tow": np.zeros((3, K, 3)),
        "formation_offset": np.repeat(offsets[:, None, :], K + 1, axis=1),
        "admm_iterations": np.full(K, 2),
        "step_seconds": np.full(K, 0.004),
        "static_obstacles": np.array([[10.0, obstacle_east, 0.5]]),
        "moving_obstacles": np.zeros((0, K + 1, 2)),
        "moving_obstacle_radii": np.zeros(0),
        "reached_goal": np.array(True),
        "reference": obj[:, :2].copy(),  # the planned path: the run followed it exactly
    }
    return results, harbour([((10.0, obstacle_east), 0.5)], waypoints=((0.0, 0.0), (20.0, 0.0)))


def test_a_clean_run_is_reached():
    results, sc = straight_run(3.5)  # object 3.0 m, ASV 2.37 m from the edge
    row = assess(results, sc)
    assert row["outcome"] == "reached" and row["violations"] == ""
    assert row["object_static_margin_m"] == pytest.approx(3.0 - OBJECT_LIMITS.safety_distance)
    assert row["asv_static_margin_m"] == pytest.approx(3.5 - 0.6275 - 0.5 - ASV_LIMITS.safety_distance)
    assert row["asv_separation_m"] == pytest.approx(2 * 0.6275)
    assert row["formation_error_max_m"] == pytest.approx(0.0, abs=1e-12) and row["iterations_median"] == 2 and row["at_cap_fraction"] == 0.0


def test_a_clearance_below_the_safety_distance_fails_the_run():
    """The object comes 2.4 m from the edge (safety 2.51 m): failed, though it arrived."""
    results, sc = straight_run(2.9)
    row = assess(results, sc)
    assert row["outcome"] == "failed"
    assert row["violations"] == "object_static_clearance"
    assert row["object_static_margin_m"] == pytest.approx(2.4 - OBJECT_LIMITS.safety_distance)


def test_thrust_reversing_and_formation_violations_fail_the_run():
    results, sc = straight_run(3.5)
    results["asv_tau"][0, 10, 0] = ASV_LIMITS.force_max[0] + 0.5
    results["asv_state"][1, 20, 3] = -0.01
    results["asv_state"][2, 30, 0] += 0.03  # 3 cm out of formation, eps_con 1 cm
    violations = assess(results, sc)["violations"].split(";")
    assert {"asv_thrust", "asv_surge_negative", "asv_velocity", "formation"} == set(violations)
    assert "formation" not in assess(results, sc, Limits(configuration="towline"))["violations"]


def test_a_run_that_stopped_with_a_reason_is_held_unless_it_was_unsafe():
    results, sc = straight_run(3.5)
    results["reached_goal"] = np.array(False)
    for state in (results["object_state"], *results["asv_state"]):  # stopped 2 m short, in formation
        state[-10:, :2], state[-11:, 3] = state[-11, :2], 0.0
    assert assess(results, sc)["outcome"] == "failed"
    results["held_reason"] = np.array("a vessel blocks the fairway")
    row = assess(results, sc)
    assert row["outcome"] == "held" and row["held_reason"] == "a vessel blocks the fairway" and row["violations"] == "not_arrived"
    unsafe, _ = straight_run(2.9)
    unsafe["held_reason"] = np.array("too late")
    assert assess(unsafe, sc)["outcome"] == "failed"


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_a_tiny_campaign_runs_end_to_end_through_the_command_line(tmp_path, capsys):
    """Two short harbours on two processes: the CSV has a row per kept seed and every column, the report is written,
    and every run that did not reach its goal is a scenario file that loads."""
    out = tmp_path / "campaign"
    code = main(["study", "campaign", "--count", "2", "--seed", "31", "--max-leg", "10", "--jobs", "2", "--out", str(out)])
    assert code == 0
    with (out / CSV_NAME).open() as file:
        reader = csv.DictReader(file)
        rows = list(reader)
    assert tuple(reader.fieldnames) == CSV_COLUMNS
    assert [int(r["seed"]) for r in rows] == [3100000, 3100002]
    for r in rows:
        assert r["outcome"] in OUTCOMES
        assert r["n_waypoints"] == "2" and float(r["length_m"]) == pytest.approx(10.0, abs=0.02)
        assert float(r["iterations_max"]) >= 1 and float(r["step_ms_median"]) > 0
        failed = out / "failed" / f"{r['seed']}.toml"
        assert failed.is_file() == (r["outcome"] != "reached")
        if failed.is_file():
            assert load_scenario(str(failed)).name == f"campaign-{r['seed']}"
    summary = (out / "summary.md").read_text()
    assert "3 scenarios drawn, 1 discarded as impossible: goal 1" in summary
    assert (out / "outcomes.png").stat().st_size > 1000
    assert "of 2 in" in capsys.readouterr().out


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads the process tree from /proc")
def test_a_campaign_stopped_by_sigterm_takes_its_runs_with_it(tmp_path):
    """Stopping the campaign (SIGTERM to it alone) stops its workers at once, not when their runs end."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cfot.cli", "study", "campaign", "--count", "4", "--seed", "3", "--jobs", "2", "--out", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60.0
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:  # the pool's workers (and its resource tracker)
            time.sleep(0.2)
            workers = _children(proc.pid)
        assert workers, "the campaign started no worker"
        time.sleep(2.0)  # into their first runs
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20.0) != 0
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(os.path.exists(f"/proc/{w}") and _alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(os.path.exists(f"/proc/{w}") and _alive(w) for w in workers), "a worker outlived its campaign"
    finally:
        if proc.poll() is None:
            proc.kill()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_goal_walled_in_is_dropped_and_a_wall_with_a_way_round_kept():
    """A ring of 14 discs round the goal, 2.5 m of water between neighbours where the object needs 5.02 m,
    one of them on the route (so no gate is threaded): no way to the goal, dropped as enclosed. The same ring
    opened on its far side (two discs gone: 11.5 m) is kept: the transport can go round to it."""
    r, count = 1.0, 14
    R = (2 * r + 2.5) / (2 * math.sin(math.pi / count))  # neighbours' centres 4.5 m apart
    angles = math.pi + 2 * math.pi * np.arange(count) / count  # the first on the route, south of the goal
    ring = [((40.0 + R * math.cos(a), R * math.sin(a)), r) for a in angles]
    assert reasons(harbour(ring)) == ["enclosed"]
    opened = [d for k, d in enumerate(ring) if k not in (count // 2, count // 2 + 1)]
    assert reasons(harbour(opened)) == []
