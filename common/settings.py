"""Settings every command shares: the rig name and the YAML settings files, each read one way.

Precedence everywhere: a flag (or keyword argument), then the environment, then a file, then the
default. The Zenoh settings follow the same order in ``common.session.resolve``. A file that is
missing or cannot be read is one sentence naming it (a ConfigError, a ValueError; exit code 2 at the
command line).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from common.errors import ConfigError
from common.keys import check_rig

DEFAULT_RIG = "default"


def state_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where services keep what must survive a restart (run-time params, tare offsets):
    ``$GRASPQ_STATE_DIR``, else ``$XDG_STATE_HOME/graspq``, else ``~/.local/state/graspq``."""
    env = os.environ if env is None else env
    explicit = env.get("GRASPQ_STATE_DIR")
    if explicit:
        return Path(explicit)
    xdg = env.get("XDG_STATE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".local" / "state") / "graspq"


def rig_name(value: str | None = None, env: Mapping[str, str] | None = None) -> str:
    """The rig: ``value`` (a ``--rig`` flag), then ``GRASPQ_RIG``, then ``default``; checked."""
    env = os.environ if env is None else env
    if value:
        return check_rig(value)
    from_env = env.get("GRASPQ_RIG")
    if from_env:
        try:
            return check_rig(from_env)
        except ValueError as exc:
            raise ValueError(f"GRASPQ_RIG: {str(exc).removeprefix('--rig: ')}") from None
    return DEFAULT_RIG


def load_yaml(path: str | Path, source: str = "--config", section: str | None = None) -> dict[str, Any]:
    """The mapping a YAML settings file holds; ``section``: that top-level mapping if the file has one.

    ``source`` names where the path came from (a flag or variable) in the error.
    """
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"{source} {path}: no such file")
    try:
        data = yaml.safe_load(file.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{source} {path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{source} {path}: not a text file") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "cannot be parsed"
        raise ConfigError(f"{source} {path}: not valid YAML: {problem}{where}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source} {path}: must hold a mapping of settings, not a {type(data).__name__}")
    if section is not None and isinstance(data.get(section), dict):
        data = data[section]
    return dict(data)


def file_path(flag_value: str | None, variable: str, flag: str = "--config") -> tuple[str | None, str]:
    """A settings file's path from its flag, else its environment variable, with the name of its source."""
    if flag_value:
        return flag_value, flag
    from_env = os.environ.get(variable) or None
    return from_env, variable


def whole_number(value: str, source: str) -> int:
    """``value`` (from a flag or variable named ``source``) as an int; ValueError names the source."""
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{source}: {value!r} is not a whole number") from None
