"""``cfot study faults``: its cases, and one real case run end to end on a short harbour."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest

from cfot.cli import main
from cfot.fault_study import BURST_AGENT, BURST_STEPS, CSV_NAME, FIGURE_NAME, TABLE_NAME, cases, write_burst
from cfot.protocol.faults import load_rules

SHORT = 'name = "short"\ndt = 1.0\nspeed = 0.4\nwaypoints = [[0.0, 0.0], [3.0, 0.0]]\n'  # 31 s to the goal


def test_the_cases_are_the_issues_and_only_those_that_draw_at_random_take_every_seed(tmp_path):
    burst = tmp_path / "burst.toml"
    write_burst(burst, 120.0, 1.0)
    all_cases = cases(1.0, burst, 120.0)
    assert [c.name for c in all_cases][:7] == ["drop 0%", "drop 5%", "drop 10%", "drop 20%", "drop 30%", "delay 0.1 Ts", "delay 0.3 Ts"]
    assert {c.name: c.seeds((1, 2, 3)) for c in all_cases}["drop 20%"] == (1, 2, 3)
    assert [c.seeds((1, 2, 3)) for c in all_cases if not c.name.startswith("drop") or c.name == "drop 0%"] == [(1,)] * 4
    assert dict(zip(*[iter(all_cases[6].flags)] * 2)) == {"--delay": "0.3"}  # x Ts, in seconds
    # The burst: a faults file the run accepts, every sample of agent/2 lost for 3 steps from 120 s.
    (rule,) = load_rules(str(burst))
    assert (rule.sender, rule.receiver, rule.start, rule.until, rule.fault.drop) == (BURST_AGENT, "*", 120.0, 120.0 + BURST_STEPS, 1.0)


def test_the_study_runs_a_case_and_writes_its_csv_table_and_figure(tmp_path):
    """The burst case on a 31 s harbour, agent/2 silent from 5 s: a whole cfot run, then the three files."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    out = tmp_path / "study"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "study", "faults", "--scenario", str(scenario), "--cases", "burst", "--burst-at", "5",
         "--seeds", "4", "5", "--out", str(out)],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    rows = list(csv.DictReader(open(out / CSV_NAME)))
    assert len(rows) == 1 and rows[0]["seed"] == "4"  # the burst draws nothing at random: one run
    row = rows[0]
    assert row["complete"] == "True" and float(row["final_m"]) < 0.5 and float(row["worst_margin_m"]) >= 0
    assert int(row["dropped"]) > 0 and int(row["reused"]) > 0  # agent/2's predictions of those 3 steps stood in for
    table = (out / TABLE_NAME).read_text()
    assert "| burst: agent/2 silent 3 steps from 5 s | 1 |" in table and table in done.stdout
    assert (out / FIGURE_NAME).stat().st_size > 10_000


@pytest.mark.parametrize("flags,named", [(["--cases", "jitter"], "no case of the study starts with jitter"),
                                         (["--config", "towline"], "constant configuration only"),
                                         (["--scenario", "atlantis"], "atlantis"), (["--burst-at", "nan"], "--burst-at")])
def test_a_bad_study_argument_is_refused_in_one_line_before_anything_runs(tmp_path, capsys, flags, named):
    out = tmp_path / "refused"
    assert main(["study", "faults", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert named in err and err.strip().count("\n") == 0
    assert not (out / "runs").exists()
