"""The Zenoh key space: every key graspq publishes, queries or declares, built in one place."""

from __future__ import annotations

import re

PREFIX = "graspq"
#: the liveliness tokens of every rig on the network
ALIVE_ANY_RIG = f"{PREFIX}/*/@alive/*"
_RIG = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_rig(rig: str) -> str:
    """Return ``rig`` if it is one key chunk (letters, digits, ``_``, ``-``), else raise ValueError."""
    if not _RIG.match(rig):
        raise ValueError(f"--rig: {rig!r} must be letters, digits, '_' or '-' (one key chunk)")
    return rig


class Keys:
    """Keys of one rig: ``graspq/<rig>/...``."""

    def __init__(self, rig: str = "default") -> None:
        self.rig = check_rig(rig)
        self.root = f"{PREFIX}/{rig}"

    def of(self, service: str, *parts: str) -> str:
        """``graspq/<rig>/<service>/<parts...>``."""
        return "/".join((self.root, service, *parts))

    @property
    def joints(self) -> str:
        return self.of("hand", "joints")

    @property
    def forces(self) -> str:
        return self.of("tactile", "forces")

    @property
    def pose(self) -> str:
        return self.of("tracker", "pose")

    @property
    def metrics(self) -> str:
        return self.of("quality", "metrics")

    def status(self, service: str) -> str:
        return self.of(service, "status")

    def alive(self, service: str) -> str:
        return f"{self.root}/@alive/{service}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/@alive/*"
