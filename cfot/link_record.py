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
  and ``inbox``: for each subscription, ``accepted``, ``dropped`` and ``by_reason``
  (the Reject codes: ``stale`` counts the duplicates refused, ``overflow`` the samples
  a full queue lost).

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


def record_of(me: Participant) -> dict:
    """The participant's link record (what ``<name>.link.json`` holds)."""
    inboxes = {
        selector: {"accepted": stats.accepted, "dropped": stats.dropped, "by_reason": {r.value: n for r, n in sorted(stats.by_reason.items(), key=lambda i: i[0].value)}}
        for selector, stats in me.inbox_stats().items()
    }
    return {"participant": me.sender, "seed": me.faults.plan.seed, "injected": me.faults.totals(), "inbox": inboxes}


def write_link_record(me: Participant, directory: str | None, log: logging.Logger) -> None:
    """Log the participant's totals, and write its two files into ``directory`` (if given). Never raises."""
    try:
        record = record_of(me)
        refused = Counter()
        for inbox in record["inbox"].values():
            refused.update(inbox["by_reason"])
        accepted = sum(inbox["accepted"] for inbox in record["inbox"].values())
        injected = ", ".join(f"{fault} {n}" for fault, n in record["injected"].items())
        log.info(
            "link: faults injected: %s; inboxes accepted %d, refused or dropped %s",
            injected, accepted, ", ".join(f"{reason} {n}" for reason, n in sorted(refused.items())) or "none",
        )
        if directory is None:
            return
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        name = me.sender.replace("/", "")
        with open(folder / f"{name}{EVENTS_SUFFIX}", "w") as file:
            for event in list(me.faults.events):
                file.write(json.dumps(event) + "\n")
        (folder / f"{name}{RECORD_SUFFIX}").write_text(json.dumps(record, indent=2) + "\n")
    except Exception as err:  # the run's results matter more than its link record
        log.warning("could not write the link record: %s", err)


def totals(directory: Path) -> dict | None:
    """Every participant's link record in ``directory``, added up (None if there is none).

    ``injected`` and ``refused`` (the inboxes' drops by reason) in all, ``accepted``, and
    the same by participant (``by_participant``).
    """
    records = sorted(directory.glob(f"*{RECORD_SUFFIX}")) if directory.is_dir() else []
    if not records:
        return None
    injected, refused, accepted, by_participant = Counter(), Counter(), 0, {}
    seed = None
    for path in records:
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        seed = record.get("seed", seed)
        mine_refused = Counter()
        mine_accepted = 0
        for inbox in record.get("inbox", {}).values():
            mine_refused.update(inbox.get("by_reason", {}))
            mine_accepted += inbox.get("accepted", 0)
        injected.update(record.get("injected", {}))
        refused.update(mine_refused)
        accepted += mine_accepted
        by_participant[record.get("participant", path.stem)] = {
            "injected": record.get("injected", {}), "accepted": mine_accepted, "refused": dict(sorted(mine_refused.items())),
        }
    return {
        "seed": seed,
        "injected": {fault: injected.get(fault, 0) for fault in FAULTS},
        "accepted": accepted,
        "refused": dict(sorted(refused.items())),
        "by_participant": by_participant,
    }
