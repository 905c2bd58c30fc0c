"""protocol/README.md documents the schema that the code declares."""

from __future__ import annotations

from cfot.protocol import describe, keys
from cfot.protocol.errors import Reject
from cfot.protocol.messages import Header, all_kinds
from cfot.protocol.schema import wire_fields

TEXT = describe.README.read_text()


def test_generated_schema_block_matches_the_code():
    assert describe.readme_block(TEXT) == describe.render(), (
        "protocol/README.md is out of date: run python -m cfot.protocol.describe --write"
    )


def test_every_field_of_every_kind_and_of_the_header_is_documented_with_its_unit():
    block = describe.readme_block(TEXT)
    for cls in [Header, *(info.payload_type for info in all_kinds())]:
        for name, doc in wire_fields(cls):
            assert f"| `{name}` |" in block, (cls.__name__, name)
            if doc.unit:
                assert doc.unit in block


def test_every_key_and_reason_is_documented():
    run = "<run>"
    patterns = [
        "cfot/<run>/plant/state", "cfot/<run>/agent/<i>/prediction",
        "cfot/<run>/agent/<i>/command", "cfot/<run>/coordinator/plan",
        "cfot/<run>/coordinator/command", "cfot/<run>/coordinator/control",
        "cfot/<run>/<role>[/<i>]/heartbeat", "cfot/<run>/alive/<role>[/<i>]",
        "cfot/<run>/agent/*/prediction", "cfot/<run>/**",
    ]
    for pattern in patterns:
        assert f"`{pattern}`" in TEXT, pattern
    for role, topics in keys.TOPICS.items():
        for topic in topics:
            assert f"/{topic}`" in TEXT, (role, topic)
    for reason in Reject:
        assert f"`{reason.value}`" in TEXT, reason
    assert run in TEXT
