"""Render the schema as Markdown: the generated part of ``protocol/README.md``.

``python -m cfot.protocol.describe`` prints it; ``python -m cfot.protocol.describe --write``
replaces the block between the markers in the README. A test fails when the README
and the schema disagree.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cfot.protocol.errors import Reject
from cfot.protocol.messages import Header, all_kinds
from cfot.protocol.schema import DIMENSIONS, SCHEMA_VERSION, wire_fields

README = Path(__file__).with_name("README.md")
BEGIN = "<!-- BEGIN GENERATED SCHEMA (python -m cfot.protocol.describe --write) -->"
END = "<!-- END GENERATED SCHEMA -->"

_KEY_OF_TOPIC = {
    ("plant", "state"): "cfot/<run>/plant/state",
    ("agent", "prediction"): "cfot/<run>/agent/<i>/prediction",
    ("agent", "command"): "cfot/<run>/agent/<i>/command",
    ("coordinator", "plan"): "cfot/<run>/coordinator/plan",
    ("coordinator", "command"): "cfot/<run>/coordinator/command",
    ("coordinator", "control"): "cfot/<run>/coordinator/control",
}


def _key_pattern(topic: str, publishers: tuple[str, ...]) -> str:
    if topic == "heartbeat":
        return "cfot/<run>/<role>[/<i>]/heartbeat"
    return ", ".join(f"`{_KEY_OF_TOPIC[(role, topic)]}`" for role in publishers)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _field_table(cls: type) -> list[str]:
    lines = ["| field | type | unit | meaning |", "| --- | --- | --- | --- |"]
    for name, doc in wire_fields(cls):
        unit = _cell(doc.unit or "-")
        lines.append(f"| `{name}` | {_cell(doc.spec.describe())} | {unit} | {_cell(doc.doc)} |")
    return lines


def render() -> str:
    """The generated Markdown block (without the markers)."""
    out = [f"Schema version **{SCHEMA_VERSION}**.", "", "### Header (every message)", ""]
    out += _field_table(Header)
    out += ["", "### Dimensions", "", "| symbol | meaning | min | max |"]
    out += ["| --- | --- | --- | --- |"]
    out += [f"| `{d.name}` | {d.doc} | {d.minimum} | {d.maximum} |" for d in DIMENSIONS.values()]
    out += ["", "### Kinds", "", "| kind | name | key | publishers | listeners |"]
    out += ["| --- | --- | --- | --- | --- |"]
    for info in all_kinds():
        key = _key_pattern(info.topic, info.publishers)
        if not key.startswith("`"):
            key = f"`{key}`"
        out.append(
            f"| {int(info.kind)} | `{info.payload_type.__name__}` | {key} | "
            f"{', '.join(info.publishers)} | {', '.join(info.listeners)} |"
        )
    for info in all_kinds():
        cls = info.payload_type
        out += ["", f"### {int(info.kind)}. `{cls.__name__}` ({info.kind.name})", ""]
        out += [(cls.__doc__ or "").strip(), ""]
        checks = [f"`{f}` must equal the sender's index" for f in info.index_fields]
        checks += [f"`{f}` must equal the sender's role" for f in info.role_fields]
        if checks:
            out += ["Checked on receipt: " + "; ".join(checks) + ".", ""]
        out += _field_table(cls)
    out += ["", "### Reject reasons", "", "| code | meaning |", "| --- | --- |"]
    out += [f"| `{r.value}` | {_cell(r.doc)} |" for r in Reject]
    return "\n".join(out)


def readme_block(text: str) -> str:
    """The generated block currently in the README text."""
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    return text[start:end].strip("\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--write", action="store_true", help=f"rewrite the block in {README}")
    args = parser.parse_args()
    block = render()
    if not args.write:
        print(block)
        return
    text = README.read_text()
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    README.write_text(text[:start] + "\n" + block + "\n" + text[end:])


if __name__ == "__main__":
    main()
