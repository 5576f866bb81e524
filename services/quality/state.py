"""The quality service's state file: run-time params kept across restarts, written atomically."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from common.settings import state_dir

VERSION = 1


def default_state_file(rig: str) -> Path:
    return state_dir() / f"quality-{rig}.json"


def load_params(path: Path) -> dict[str, Any] | None:
    """The params map saved in ``path``, or None when there is no file; ValueError when the file
    is not one this service wrote."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise ValueError(f"{path}: not JSON") from None
    if not isinstance(data, dict) or data.get("v") != VERSION or not isinstance(data.get("params"), dict):
        raise ValueError(f'{path}: expected {{"v": {VERSION}, "params": {{...}}}}')
    return dict(data["params"])


def save_params(path: Path, params: dict[str, Any]) -> None:
    """Write ``params`` to ``path`` so that a crash leaves the old file or the new one, never half
    of one: a temporary file in the same directory, flushed to disk, then renamed over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as file:
            json.dump({"v": VERSION, "params": params}, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
