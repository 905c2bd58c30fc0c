"""The live view of ``cfot monitor``: a :class:`cfot.traffic.Traffic` snapshot as ``rich`` tables."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table
from rich.text import Text

STEPS_SHOWN = 8  # the latest steps in the table of the negotiation


def _f(value, fmt: str = ".2f", none: str = "-") -> str:
    return none if value is None else format(value, fmt)


def render(snapshot: dict) -> Group:
    """Participants, traffic per key, refusals and the latest steps of the negotiation."""
    who = Table(title=f"run {snapshot['run']}: {snapshot['observed_s']:.1f} s observed" + (" (ended)" if snapshot["ended"] else ""), title_justify="left")
    for column in ("participant", "alive", "joined s", "last heard s ago", "messages"):
        who.add_column(column, justify="left" if column == "participant" else "right")
    for name, p in snapshot["participants"].items():
        who.add_row(name, "yes" if p["alive"] else Text("no", style="red"), _f(p["joined_s"], ".1f"), _f(p["last_heard_ago_s"], ".2f"), str(p["messages"]))
    keys = Table(title=f"per key of cfot/{snapshot['run']}/ (latency: receive minus sent_at; hosts' clocks apart count in it)", title_justify="left")
    for column in ("key", "kind", "messages", "msg/s", "kB/s", "latency ms median", "p99", "lost", "refused"):
        keys.add_column(column, justify="left" if column in ("key", "kind") else "right")
    prefix = f"cfot/{snapshot['run']}/"
    for key, k in snapshot["keys"].items():
        refused = ", ".join(f"{r} {n}" for r, n in k["refused"].items())
        keys.add_row(
            key.removeprefix(prefix), k["kind"], str(k["count"]), f"{k['recent_rate_hz']:.1f}", f"{k['recent_bytes_per_s'] / 1e3:.1f}",
            _f(k["latency_ms"]["median"]), _f(k["latency_ms"]["p99"]), Text(str(k["gaps"]), style="red" if k["gaps"] else ""),
            Text(refused, style="red") if refused else "",
        )
    refused = snapshot["refused"]
    refusals = Text(f"refused: {refused['total']}" + (": " + ", ".join(f"{r} {n}" for r, n in refused["by_reason"].items()) if refused["total"] else ""))
    steps = snapshot["steps"]
    negotiation = Table(title=f"negotiation: {steps['count']} steps", title_justify="left")
    for column in ("step", "ADMM iterations", "primal residual", "dual residual", "step ms", "reused predictions", "tracking error m"):
        negotiation.add_column(column, justify="right")
    for i in range(max(0, steps["count"] - STEPS_SHOWN), steps["count"]):
        negotiation.add_row(
            str(steps["step"][i]), str(steps["iterations"][i]), _f(steps["primal_residual"][i], ".2e"), _f(steps["dual_residual"][i], ".2e"),
            f"{steps['step_ms'][i]:.1f}", str(steps["reused_predictions"][i]), _f(steps["tracking_error_m"][i], ".3f"),
        )
    parts = [who, keys, refusals, negotiation]
    if "summary" in steps:
        s = steps["summary"]
        parts.append(Text(
            f"iterations median {s['iterations_median']:.0f} (max {s['iterations_max']}); step median {s['step_ms_median']:.1f} ms "
            f"(p99 {s['step_ms_p99']:.1f}); reused predictions {s['reused_predictions']}; tracking error max {_f(s['tracking_error_m_max'], '.3f')} m"
        ))
    return Group(*parts)
