"""One run's configuration: a scenario file made into one validated object.

``cfot simulate``, ``cfot run`` and every standalone process (``cfot plant``,
``cfot coordinator``, ``cfot agent``) build their configuration here, the same way, so
that a process refuses exactly what ``cfot simulate`` refuses, with the same message,
before it opens a session. A scenario's optional tables each override one settings
class (``[run]``, ``[asv]``, ``[object]``, ``[admm]``, ``[allocation]``,
``[reference]``, ``[passage]``, ``[environment]``); a key no class has, or a value of the wrong kind, is refused,
naming the file and the key.

Also here: the choice lists a run is made of (configurations, clocks; the plant kinds
and damping models are the plant's own), and the options each process of a
distributed run is told on its command line (``ProcessOptions``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from cfot.agents.controller import AsvSettings
from cfot.coordinator.allocation import AllocationSettings
from cfot.coordinator.object_mpc import ObjectSettings
from cfot.optim.admm import AdmmSettings
from cfot.optim.passage import PassageSettings
from cfot.optim.velocity_filter import checked_easing
from cfot.plant.environment import EnvironmentSettings
from cfot.plant.reference import ReferenceSettings
from cfot.plant.scenario import Scenario, ScenarioError, load_scenario, override
from cfot.plant.kinds import PLANT_KINDS, applies_on, check_plant_choice
from cfot.plant.tension_loop import TensionLoopSettings
from cfot.plant.vessel import DAMPING_KINDS
from cfot.protocol.faults import Fault, FaultPlan, FaultRule, load_rules
from cfot.protocol.silence import DEFAULT_THRESHOLD as DEFAULT_SILENCE

#: The paper's two configurations: "constant" (straight massless lines at fixed offsets)
#: and "towline" (the side lines sized by the elastic catenary, Eqs. (6)-(7)).
CONFIGURATIONS: tuple[str, ...] = ("constant", "towline")

#: How a distributed run keeps time: "lockstep" (the plant waits for every command:
#: reproducible) or "realtime" (a tick every Ts / time_scale of wall time).
CLOCKS: tuple[str, ...] = ("lockstep", "realtime")

#: What carries the samples of ``cfot run``: "tcp" (reliable), or "udp": best effort on Zenoh
#: UDP links, a lost packet lost, the declarations and liveliness on a TCP link beside each.
LINKS: tuple[str, ...] = ("tcp", "udp")

#: The optional tables a scenario file may hold, each the field of ``Config`` it overrides.
TABLES: tuple[str, ...] = ("run", "asv", "object", "admm", "allocation", "reference", "passage", "environment")




@dataclass(frozen=True)
class RunSettings:
    """How a run starts and ends, and what the water is."""

    goal_tolerance: float = 0.5  # m: the run ends when the object is this close to the last waypoint, at rest
    goal_speed: float = 0.05  # m/s: "at rest"
    extra_time: float = 200.0  # s beyond the reference's duration before the run fails
    object_scale: float = 2.0  # the object is CyberShip II Froude-scaled by this length factor
    damping: str = "linear"  # one of DAMPING_KINDS: "linear" (the paper's) or "nonlinear" (Skjetne et al. 2004)
    coupled_rtol: float = 1e-8  # the coupled plant's integrator (LSODA): relative tolerance on the joint state
    tension_loop: float = 320.0  # N s/m: the ASVs' onboard tension loop on a taut line's stretch rate (coupled plant; 0: off)
    max_duration: float = 4 * 3600.0  # s of model time a run may last at most: its records are kept in memory, its realtime run in wall time
    current_estimate: str = "ideal"  # on which plants the controllers estimate the current (cfot.optim.disturbance): one of cfot.plant.kinds.PLANT_CHOICES
    current_gain: float = 0.1  # per sample: the estimate's filter gain L (DisturbanceSettings.gain)
    stop_easing: float = 0.5  # each surge one sample on kept >= this times its value now, in the velocity filters (cfot.optim.velocity_filter.easing_rows)
    stop_easing_plants: str = "coupled"  # on which plants the stops are eased: one of cfot.plant.kinds.PLANT_CHOICES

    def __post_init__(self) -> None:
        if self.damping not in DAMPING_KINDS:
            raise ValueError(f"run.damping must be one of {DAMPING_KINDS}, got {self.damping!r}")
        if not (math.isfinite(self.coupled_rtol) and 0.0 < self.coupled_rtol < 1e-3):
            raise ValueError(f"run.coupled_rtol must be a relative tolerance within (0, 1e-3), got {self.coupled_rtol!r}")
        TensionLoopSettings(damping=self.tension_loop)  # ValueError naming damping
        check_plant_choice("run.current_estimate", self.current_estimate)
        if not (math.isfinite(self.current_gain) and 0.0 <= self.current_gain <= 1.0):
            raise ValueError(f"run.current_gain must be within [0, 1], got {self.current_gain!r}")
        try:
            checked_easing(self.stop_easing)
        except ValueError as err:
            raise ValueError(f"run.{err}") from None
        check_plant_choice("run.stop_easing_plants", self.stop_easing_plants)

    def estimates_current(self, plant: str) -> bool:
        """Whether the controllers estimate the current on ``plant`` (one of PLANT_KINDS).

        Not on the coupled plant by default: there the lines' force errors, which a constant
        disturbance does not model, were taken for currents of up to 0.38 m/s and the runs came
        out worse than without (README, "The coupled plant").
        """
        return applies_on(self.current_estimate, plant)

    def stop_easing_on(self, plant: str) -> float:
        """The controllers' stop easing on ``plant`` (0: a stop may take the speed to zero in one sample).

        On the coupled plant only by default. There the velocity filters' one-sample model
        misses what the lines do as their brake is released: with the filters cutting the
        surge to zero in a sample, 32 of 50 campaign harbours ended with an ASV (and mostly
        the object) astern where the transport came to rest: of 12 run again, 7 only in the
        last sample at the goal (by 0.1-2.4 mm/s), 5 where it stopped to give way. On the ideal
        plant the filters' model is the plant, and a stop cut to zero stays at zero.
        """
        return self.stop_easing if applies_on(self.stop_easing_plants, plant) else 0.0


@dataclass(frozen=True)
class Config:
    """Everything a run is made of: the scenario, the two choices, and every settings class."""

    scenario: Scenario
    configuration: str = "constant"  # one of CONFIGURATIONS
    plant: str = "ideal"  # one of PLANT_KINDS
    run: RunSettings = field(default_factory=RunSettings)
    asv: AsvSettings = field(default_factory=AsvSettings)
    object: ObjectSettings = field(default_factory=ObjectSettings)
    admm: AdmmSettings = field(default_factory=AdmmSettings)
    allocation: AllocationSettings = field(default_factory=AllocationSettings)
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)
    passage: PassageSettings = field(default_factory=PassageSettings)
    environment: EnvironmentSettings = field(default_factory=EnvironmentSettings)  # the water: only the plant knows it

    def __post_init__(self) -> None:
        if self.configuration not in CONFIGURATIONS:
            raise ValueError(f"configuration must be one of {CONFIGURATIONS}, got {self.configuration!r}")
        if self.plant not in PLANT_KINDS:
            raise ValueError(f"plant must be one of {PLANT_KINDS}, got {self.plant!r}")
        if self.object.horizon != self.asv.horizon:
            raise ValueError(f"the object's horizon ({self.object.horizon}) must equal the ASVs' ({self.asv.horizon})")
        legs = np.diff(self.scenario.waypoints_array(), axis=0)
        length = float(np.hypot(legs[:, 0], legs[:, 1]).sum())
        duration = length / self.scenario.speed + self.run.extra_time
        if duration > self.run.max_duration:
            raise ValueError(
                f"the route is {length:.0f} m long: at {self.scenario.speed} m/s, with run.extra_time, the run would last up to "
                f"{duration:.0f} s, longer than a run can hold (run.max_duration = {self.run.max_duration:.0f} s)"
            )


def config_from_scenario(scenario: Scenario, configuration: str = "constant", plant: str = "ideal") -> Config:
    """The configuration of ``scenario``: its optional tables applied to the defaults, all of it checked.

    Raises ScenarioError naming the file and what is wrong (an unknown table, an unknown
    or ill-typed key, settings that contradict each other).
    """
    for name in scenario.tables:
        if name not in TABLES:
            raise ScenarioError(f"{scenario.source}: [{name}]: unknown table; valid tables are {', '.join(TABLES)}")
    try:
        defaults = {f.name: f.default_factory() for f in fields(Config) if f.name in TABLES}
        tables = {name: override(defaults[name], table, name) for name, table in scenario.tables.items()}
        return Config(scenario=scenario, configuration=configuration, plant=plant, **tables)
    except ValueError as err:  # ScenarioError too: override names the table and the key, not the file
        raise ScenarioError(f"{scenario.source}: {err}") from err


def load_config(source: str | Path, configuration: str = "constant", plant: str = "ideal") -> Config:
    """The configuration of a builtin scenario's name or a TOML file's path (ScenarioError if unusable)."""
    return config_from_scenario(load_scenario(source), configuration, plant)


@dataclass(frozen=True)
class ProcessOptions:
    """What each process of a distributed run is told on its command line, beside its scenario."""

    run: str = "cfot"  # run id: the key namespace cfot/<run>/...
    scenario: str = "rotterdam"  # builtin name or TOML file
    configuration: str = "constant"  # one of CONFIGURATIONS
    plant: str = "ideal"  # one of PLANT_KINDS (the plant process only)
    clock: str = "lockstep"  # one of CLOCKS
    time_scale: float = 1.0  # realtime: simulated seconds per wall second
    deadline: float = 10.0  # s: the longest a lockstep wait lasts before a message is taken as lost
    startup: float = 60.0  # s: how long the plant waits for every participant to join
    out: str | None = None  # the plant writes results.npz here
    progress: bool = False  # the plant writes a line of progress per step on standard output (for cfot run's bar)
    log_level: str = "info"  # the least severe log lines each process writes
    drop: float = 0.0  # probability that a sample is lost, on every link
    delay: float = 0.0  # s every sample is held, on every link
    jitter: float = 0.0  # s, up to which a uniformly drawn extra delay is added
    duplicate: float = 0.0  # probability that a sample arrives twice, on every link
    reorder: float = 0.0  # probability that a sample is passed by the next one, on every link
    seed: int = 0  # the seed of every participant's fault draws
    faults: str | None = None  # a faults file (TOML [[rule]] tables: a plan per link), beside the flags' rule
    link_log: str | None = None  # directory where each participant writes its fault log and inbox counts at its end
    expect: tuple[tuple[str, float], ...] = ()  # the plant, lockstep: (participant, simulated s) at which it is waited for (a restart)
    hold: tuple[float, ...] = ()  # the plant, lockstep: simulated s at which it pauses for the launcher to carry out a process fault
    silence: float | None = None  # s of wall time without a message before a peer is logged as silent; None: silence_after's default

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        for name in ("time_scale", "deadline", "startup"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.silence is not None and not (math.isfinite(self.silence) and self.silence > 0):
            raise ValueError(f"silence must be a positive number of seconds, got {self.silence!r}")
        Fault(drop=self.drop, delay=self.delay, jitter=self.jitter, duplicate=self.duplicate, reorder=self.reorder)  # FaultError

    def fault_plan(self) -> FaultPlan:
        """The run's message faults: the flags' rule (every link, all the time), then the file's rules.

        Raises FaultError naming the file and the key if the file is refused.
        """
        flags = Fault(drop=self.drop, delay=self.delay, jitter=self.jitter, duplicate=self.duplicate, reorder=self.reorder)
        rules = (FaultRule(flags),) if flags.active else ()
        if self.faults:
            rules += load_rules(self.faults)
        return FaultPlan(rules=rules, seed=self.seed)

    def config(self) -> Config:
        """The run's configuration, from the scenario and the choices these options name."""
        return load_config(self.scenario, self.configuration, self.plant)

    def silence_after(self, dt: float) -> float:
        """Seconds of wall time without a message after which a peer is logged as silent:
        ``silence`` if given, else 2 s, and at least three realtime ticks (a peer may speak once a tick)."""
        if self.silence is not None:
            return self.silence
        return max(DEFAULT_SILENCE, 3 * dt / self.time_scale) if self.clock == "realtime" else DEFAULT_SILENCE

    def round_timeout(self, dt: float) -> float:
        """How long a participant waits for one message of a negotiation round."""
        if self.clock == "lockstep":
            return self.deadline
        return 0.25 * dt / self.time_scale
