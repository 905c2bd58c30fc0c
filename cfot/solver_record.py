"""Solver faults, step by step: which participant's solve failed, in which step, and why.

A failed or infeasible QP, a plan that is not finite, a failed allocation: the
controllers replace it by the shifted previous plan and count it (``AsvController``,
``Coordinator``). This module keeps the record of each one, per step:

- in ``cfot simulate`` the run collects them from its controllers (``SolverFaults.add``);
- in ``cfot run`` each controller's process appends a JSON line per fault to
  ``logs/<name>.solver.jsonl`` as it happens, flushed, so that a crash loses nothing
  written before it; the launcher reads them all back (:func:`read_records`) into
  results.npz and summary.json at the run's end.

results.npz holds them as four arrays of the same length F, one entry a fault, in the
order of (step, participant, iteration): ``solver_fault_step`` (int),
``solver_fault_iteration`` (int, the ADMM iteration; 0 for a step's opening),
``solver_fault_participant`` (str, ``agent/2``, ``coordinator``) and
``solver_fault_reason`` (str); summary.json has ``solver_faults``: the total, the count
by participant, and the steps with one.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, TextIO

import numpy as np

SUFFIX = ".solver.jsonl"
ARRAYS = ("solver_fault_step", "solver_fault_iteration", "solver_fault_participant", "solver_fault_reason")

log = logging.getLogger("cfot.solver_record")


@dataclass(frozen=True)
class SolverFault:
    """One solve that failed and was replaced by the shifted previous plan."""

    participant: str  # agent/2, coordinator
    step: int
    iteration: int  # ADMM iteration of the step (0: its opening)
    reason: str

    def as_json(self) -> dict:
        return {"participant": self.participant, "step": self.step, "iteration": self.iteration, "reason": self.reason}


class SolverFaults:
    """One participant's solver faults; with a ``directory``, each is appended to its file there, flushed."""

    def __init__(self, participant: str, directory: str | Path | None = None) -> None:
        self.participant = participant
        self.faults: list[SolverFault] = []
        self._file: TextIO | None = None
        if directory is not None:
            try:
                folder = Path(directory)
                folder.mkdir(parents=True, exist_ok=True)
                self._file = open(folder / f"{participant.replace('/', '')}{SUFFIX}", "a")
            except OSError as err:  # the run matters more than its record
                log.warning("%s: solver faults will not be recorded in %s: %s", participant, directory, err)

    def add(self, step: int, iteration: int, reason: str) -> SolverFault:
        fault = SolverFault(self.participant, int(step), int(iteration), str(reason))
        self.faults.append(fault)
        if self._file is not None:
            try:
                self._file.write(json.dumps(fault.as_json()) + "\n")
                self._file.flush()
            except OSError as err:
                log.warning("%s: could not record a solver fault: %s", self.participant, err)
        return fault

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> SolverFaults:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def read_records(directory: Path) -> list[SolverFault]:
    """Every participant's solver faults written in ``directory``, in order (a line cut short by a crash, or not
    a record, is skipped with a warning)."""
    faults = []
    paths = sorted(Path(directory).glob(f"*{SUFFIX}")) if Path(directory).is_dir() else []
    for path in paths:
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                faults.append(SolverFault(str(d["participant"]), int(d["step"]), int(d["iteration"]), str(d["reason"])))
            except (ValueError, KeyError, TypeError):
                log.warning("%s line %d: not a solver fault record, skipped", path, n)
    return ordered(faults)


def ordered(faults: list[SolverFault]) -> list[SolverFault]:
    return sorted(faults, key=lambda f: (f.step, f.participant, f.iteration))


def as_arrays(faults: list[SolverFault]) -> dict[str, np.ndarray]:
    """The four arrays of results.npz (see the module's docstring)."""
    faults = ordered(faults)
    return {
        "solver_fault_step": np.array([f.step for f in faults], dtype=int),
        "solver_fault_iteration": np.array([f.iteration for f in faults], dtype=int),
        "solver_fault_participant": np.array([f.participant for f in faults], dtype=str),
        "solver_fault_reason": np.array([f.reason for f in faults], dtype=str),
    }


def of_results(results: Mapping[str, np.ndarray]) -> list[SolverFault]:
    """The faults results.npz's arrays hold (none if it has none)."""
    if "solver_fault_step" not in results:
        return []
    columns = [np.asarray(results[name]).tolist() for name in ARRAYS]
    return [SolverFault(p, int(s), int(i), r) for s, i, p, r in zip(*columns)]


def summary_of(faults: list[SolverFault]) -> dict:
    """summary.json's ``solver_faults``: the total, the count by participant and by reason, the steps with one."""
    by_reason = Counter(f.reason.split(" (")[0] for f in faults)  # the reason without the solver's own words
    return {
        "total": len(faults),
        "by_participant": dict(sorted(Counter(f.participant for f in faults).items())),
        "by_reason": dict(sorted(by_reason.items())),
        "steps": sorted({f.step for f in faults}),
    }
