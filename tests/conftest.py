"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest


@pytest.fixture
def nothing_starts(monkeypatch):
    """Every way a command could open a Zenoh session or start a process fails the test:
    a refusal (of a configuration, of a --secure directory) must come before any of them."""

    def started(*_args, **_kw):
        raise AssertionError("a Zenoh session was opened or a process started for input that is refused")

    import cfot.agents.process
    import cfot.coordinator.process
    import cfot.launch
    import cfot.observe
    import cfot.plant_process

    for module in (cfot.agents.process, cfot.coordinator.process, cfot.plant_process):
        monkeypatch.setattr(module, "participant_session", started)
    monkeypatch.setattr(cfot.observe, "open_session", started)
    monkeypatch.setattr(cfot.launch, "launch", started)
    monkeypatch.setattr(cfot.launch, "router_main", started)


@pytest.fixture(scope="session")
def rotterdam_in_process() -> dict:
    """cfot simulate's Rotterdam (constant configuration, ideal plant), run once for the session: what a
    lockstep distributed run must repeat (to 1e-9 m, tests/test_launch.py). Read it, never change it."""
    from cfot.config import config_from_scenario
    from cfot.plant.scenario import load_scenario
    from cfot.simulation import build, run

    return run(build(config_from_scenario(load_scenario("rotterdam"))))

