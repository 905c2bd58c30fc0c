"""Process faults of a run, scheduled in simulated time: ``--kill NAME@T[:RESTART_AFTER]``, ``--freeze NAME@T:DURATION``.

NAME is ``coordinator``, ``agent/I`` or ``plant``; T, RESTART_AFTER and DURATION are
simulated seconds, read from the plant's progress lines. The launcher (``cfot.launch``)
carries them out: a kill is SIGKILL to the participant's process group, a restart
starts the same command line again (its log appended to), a freeze is SIGSTOP and,
DURATION later, SIGCONT. The plant cannot be restarted (its state is the run's), nor
thawed by simulated time (its clock stops with it): ``--freeze plant`` and ``--kill
plant@T:R`` are refused. In lockstep the plant waits at T + RESTART_AFTER for the
restarted participant to be back (``--expect NAME@T``), so that it is gone for that
long in simulated time however long its process takes to start, and it pauses at each
time the launcher acts (``--hold T``) so that the fault falls on that step.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

NAME = re.compile(r"coordinator|plant|agent/[1-9][0-9]*")


class ProcessFaultError(ValueError):
    """A process fault that cannot be scheduled; the message names it."""


@dataclass(frozen=True)
class ProcessFault:
    """One scheduled fault."""

    action: str  # "kill" or "freeze"
    name: str  # the participant: coordinator, agent/I, plant
    at: float  # simulated s
    duration: float | None = None  # kill: simulated s until the restart (None: none); freeze: until SIGCONT

    @property
    def back_at(self) -> float | None:
        """When the participant is back (restarted or thawed), in simulated s; None: never."""
        return None if self.duration is None else self.at + self.duration


def _seconds(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise ProcessFaultError(f"{spec!r}: {what} must be a number of seconds >= 0, not {text!r}")
    return value


def parse_fault(action: str, spec: str, n_asv: int) -> ProcessFault:
    """``NAME@T[:S]`` of ``--kill`` or ``--freeze`` (ProcessFaultError naming what is wrong)."""
    name, at, rest = spec.partition("@")[0], spec.partition("@")[2], None
    if not at:
        raise ProcessFaultError(f"{spec!r}: expected NAME@T{'[:RESTART_AFTER]' if action == 'kill' else ':DURATION'}")
    at, _, rest = at.partition(":")
    if NAME.fullmatch(name) is None or (name.startswith("agent/") and int(name.split("/")[1]) > n_asv):
        raise ProcessFaultError(f"{spec!r}: NAME must be coordinator, plant or agent/1..agent/{n_asv}, not {name!r}")
    t = _seconds(at, "T", spec)
    duration = _seconds(rest, "the restart delay" if action == "kill" else "DURATION", spec) if rest else None
    if action == "freeze" and duration is None:
        raise ProcessFaultError(f"{spec!r}: --freeze needs a DURATION (NAME@T:DURATION)")
    if name == "plant" and duration is not None:
        raise ProcessFaultError(f"{spec!r}: the plant cannot be {'restarted' if action == 'kill' else 'frozen'}: the run's clock and state are its own")
    return ProcessFault(action, name, t, duration)


def parse_faults(kills: list[str], freezes: list[str], n_asv: int) -> tuple[ProcessFault, ...]:
    """Every ``--kill`` and ``--freeze``, in the order they fall due; overlapping faults of one participant are refused."""
    faults = [parse_fault("kill", s, n_asv) for s in kills] + [parse_fault("freeze", s, n_asv) for s in freezes]
    faults.sort(key=lambda f: f.at)
    for a in faults:
        for b in faults:
            if a is not b and a.name == b.name and a.at <= b.at and (a.back_at is None or b.at < a.back_at):
                raise ProcessFaultError(f"{a.name}: a fault at {b.at:g} s falls while it is still gone from the one at {a.at:g} s")
    return tuple(faults)


def expect_flags(faults: tuple[ProcessFault, ...]) -> list[str]:
    """The plant's flags: ``--expect NAME@T`` when each restarted participant is back, and
    ``--hold T`` at each time the launcher acts (lockstep: the plant pauses there for it)."""
    out: list[str] = []
    for f in faults:
        if f.action == "kill" and f.back_at is not None:
            out += ["--expect", f"{f.name}@{f.back_at!r}"]
    for t in sorted({f.at for f in faults} | {f.back_at for f in faults if f.action == "freeze"}):
        out += ["--hold", repr(t)]
    return out


def parse_expect(spec: str) -> tuple[str, float]:
    """``NAME@T`` of the plant's ``--expect``."""
    name, _, at = spec.partition("@")
    if NAME.fullmatch(name) is None or name == "plant":
        raise ProcessFaultError(f"{spec!r}: NAME must be coordinator or agent/I")
    return name, _seconds(at, "T", spec)
