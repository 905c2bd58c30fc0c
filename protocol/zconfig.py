"""Reading and writing one key of a zenoh config, in JSON, with errors that name the flag."""

from __future__ import annotations

import json
from typing import Any

import zenoh

from cfot.protocol.errors import ConfigError


def read(config: zenoh.Config, key: str) -> Any:
    """The value at ``key``, or None where the config has none."""
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def write(config: zenoh.Config, key: str, value: Any, what: str) -> None:
    """Set ``key`` to ``value``; ConfigError naming ``what`` if zenoh refuses it."""
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as error:
        raise ConfigError(f"{what}: zenoh refused it: {error}") from error
