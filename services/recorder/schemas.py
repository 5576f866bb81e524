"""The JSON Schema of each recorded key, read from docs/schemas/<key path>.json."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

SCHEMA_DIR = Path(__file__).resolve().parent.parent.parent / "docs" / "schemas"
#: the schema of a key that has none of its own: any map
FALLBACK = "message"


def key_path(key: str) -> str:
    """``graspq/<rig>/tactile/forces`` -> ``tactile/forces`` (a key outside graspq/<rig>/ as it is)."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == "graspq" else key


def schema_name(path: str) -> str:
    """The schema file (without ``.json``) for a key path: its own, else ``tracker/pose`` for any
    ``tracker/<name>`` receiver, else the fallback."""
    if (SCHEMA_DIR / f"{path}.json").is_file():
        return path
    if path.startswith("tracker/") and path.count("/") == 1:
        return "tracker/pose"
    return FALLBACK


@cache
def load(name: str) -> tuple[str, bytes]:
    """``(title, schema JSON bytes)`` of schema ``name``; a missing file is the fallback in memory,
    so a copy of graspq without docs/ still records."""
    file = SCHEMA_DIR / f"{name}.json"
    if not file.is_file():
        return "graspq.Message", json.dumps({"type": "object"}).encode()
    data = file.read_bytes()
    return str(json.loads(data).get("title", name)), data
