"""What each participant's links did in a run: the faults injected, and its inboxes' counts.

At its end every process of a distributed run logs one line of totals and, with
``--link-log DIR`` (``cfot run`` gives its ``logs/``), writes two files named after it
(``agent/2`` -> ``agent2``):

- ``DIR/<name>.faults.jsonl``: one JSON object a line per fault injected into a sample
  it received: ``t`` (s, simulated), ``wall`` (s since the participant started),
  ``fault`` (drop, delay, duplicate, reorder), ``receiver``, ``sender``, ``key``, ``n``
  (the sample's ordinal on that key and subscription: the same on every run with the
  same seed, in lockstep) and, for a delay, ``seconds``;
- ``DIR/<name>.link.json``: ``participant``, ``seed``, ``injected`` (counts by fault),
  ``inbox``: for each subscription, ``accepted``, ``dropped``, ``by_reason`` (the Reject
  codes: ``stale`` counts the duplicates refused, ``overflow`` the samples a full queue
  lost) and ``by_key`` (the same counts for each key they came on), and ``silences``:
  each peer that went silent (``protocol.silence``), from when (``from_t`` simulated s,
  ``from_wall`` s since the epoch) and until when it was heard again (``to_t``, ``to_wall``);
  and ``published``: for each key it put on, ``count``, ``first_seq`` and ``last_seq``
  (what an observer's count is checked against).

While it runs, every ``LINK_EVERY`` steps, each process logs a line of the same counts
by reason and key and writes its ``<name>.link.json`` as it stands (:class:`LinkReport`),
so that one that dies loses at most those steps' counts.

``cfot run`` adds them up into ``summary.json`` (``link``, see :func:`totals`).
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path

from cfot.protocol.faults import FAULTS
from cfot.protocol.participant import Participant

RECORD_SUFFIX = ".link.json"
EVENTS_SUFFIX = ".faults.jsonl"
LINK_EVERY = 50  # steps between two lines (and files) of a process's link counts while it runs
KEYS_SHOWN = 4  # keys named per reason in a log line, the most counted first


def _counts(counter) -> dict[str, int]:
    return {r.value: n for r, n in sorted(counter.items(), key=lambda i: i[0].value)}


def record_of(me: Participant) -> dict:
    """The participant's link record (what ``<name>.link.json`` holds)."""
    inboxes = {
        selector: {
            "accepted": stats.accepted, "dropped": stats.dropped, "by_reason": _counts(stats.by_reason),
            "by_key": {key: _counts(counts) for key, counts in sorted(stats.by_key.items())},
        }
        for selector, stats in me.inbox_stats().items()
    }
    silences = [dict(s) for s in me.silence.silences] if me.silence is not None else []
    return {"participant": me.sender, "seed": me.faults.plan.seed, "injected": me.faults.totals(), "inbox": inboxes, "silences": silences, "published": me.published()}


def counts_line(record: dict) -> str:
    """One line of a link record: the faults injected, what the inboxes accepted, what they
    refused or dropped by reason, each with the keys most counted."""
    by_reason: Counter = Counter()
    by_key: dict[str, Counter] = {}
    for inbox in record["inbox"].values():
        by_reason.update(inbox["by_reason"])
        for key, counts in inbox.get("by_key", {}).items():
            for reason, n in counts.items():
                by_key.setdefault(reason, Counter())[key] += n
    accepted = sum(inbox["accepted"] for inbox in record["inbox"].values())
    injected = ", ".join(f"{fault} {n}" for fault, n in record["injected"].items())
    refused = []
    for reason, n in sorted(by_reason.items()):
        keys = by_key.get(reason, Counter()).most_common()
        shown = ", ".join(f"{key} {m}" for key, m in keys[:KEYS_SHOWN]) + (f", {len(keys) - KEYS_SHOWN} more keys" if len(keys) > KEYS_SHOWN else "")
        refused.append(f"{reason} {n}" + (f" ({shown})" if shown else ""))
    return f"faults injected: {injected}; inboxes accepted {accepted}, refused or dropped {'; '.join(refused) or 'none'}"


def _write_record(me: Participant, directory: str, record: dict) -> None:
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{me.sender.replace('/', '')}{RECORD_SUFFIX}"
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(record, indent=2) + "\n")
    partial.replace(path)  # a reader never sees half a file


def write_link_record(me: Participant, directory: str | None, log: logging.Logger) -> None:
    """Log the participant's totals, and write its two files into ``directory`` (if given). Never raises."""
    try:
        record = record_of(me)
        log.info("link: %s", counts_line(record))
        if directory is None:
            return
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        name = me.sender.replace("/", "")
        with open(folder / f"{name}{EVENTS_SUFFIX}", "w") as file:
            for event in list(me.faults.events):
                file.write(json.dumps(event) + "\n")
        _write_record(me, directory, record)
    except Exception as err:  # the run's results matter more than its link record
        log.warning("could not write the link record: %s", err)


class LinkReport:
    """A process's link counts while it runs: every ``every`` steps a log line of them by
    reason and key (:func:`counts_line`), and its ``<name>.link.json`` as it stands."""

    def __init__(self, me: Participant, directory: str | None, log: logging.Logger, every: int = LINK_EVERY) -> None:
        if every < 1:
            raise ValueError(f"a link report comes every 1 step or more, not {every}")
        self._me, self._directory, self._log, self._every = me, directory, log, every
        self._next = every

    def step(self, k: int, t: float) -> None:
        """Step ``k`` (simulated time ``t``) is under way: report if ``every`` steps have passed since the last. Never raises."""
        if k < self._next:
            return
        self._next = (k // self._every + 1) * self._every
        try:
            record = record_of(self._me)
            self._log.info("link at step %d (t = %.0f s): %s", k, t, counts_line(record))
            if self._directory is not None:
                _write_record(self._me, self._directory, record)
        except Exception as err:
            self._log.warning("could not report the link counts: %s", err)


def totals(directory: Path) -> dict | None:
    """Every participant's link record in ``directory``, added up (None if there is none).

    ``injected`` and ``refused`` (the inboxes' drops by reason) in all, ``refused_by_key``
    (by key, then reason), ``accepted``, ``silences`` (each participant's, named), and the
    same counts by participant (``by_participant``).
    """
    records = sorted(directory.glob(f"*{RECORD_SUFFIX}")) if directory.is_dir() else []
    if not records:
        return None
    injected, refused, accepted, by_participant = Counter(), Counter(), 0, {}
    refused_by_key: dict[str, Counter] = {}
    silences: list[dict] = []
    seed = None
    for path in records:
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        seed = record.get("seed", seed)
        mine_refused = Counter()
        mine_accepted = 0
        mine_by_key: dict[str, Counter] = {}
        for inbox in record.get("inbox", {}).values():
            mine_refused.update(inbox.get("by_reason", {}))
            mine_accepted += inbox.get("accepted", 0)
            for key, counts in inbox.get("by_key", {}).items():
                mine_by_key.setdefault(key, Counter()).update(counts)
                refused_by_key.setdefault(key, Counter()).update(counts)
        who = record.get("participant", path.stem)
        silences += [{"participant": who} | s for s in record.get("silences", [])]
        injected.update(record.get("injected", {}))
        refused.update(mine_refused)
        accepted += mine_accepted
        by_participant[who] = {
            "injected": record.get("injected", {}), "accepted": mine_accepted, "refused": dict(sorted(mine_refused.items())),
            "refused_by_key": {key: dict(sorted(c.items())) for key, c in sorted(mine_by_key.items())},
        }
    return {
        "seed": seed,
        "injected": {fault: injected.get(fault, 0) for fault in FAULTS},
        "accepted": accepted,
        "refused": dict(sorted(refused.items())),
        "refused_by_key": {key: dict(sorted(c.items())) for key, c in sorted(refused_by_key.items())},
        "silences": silences,
        "by_participant": by_participant,
    }
