"""One exception tree for graspq, as python-can's ``CanError``: catch ``GraspqError`` for anything
graspq raises, or one branch. Each class also keeps the built-in base that its callers caught
before (``ValueError``, ``TimeoutError``, ``ConnectionError``), so ``except ValueError`` still works.

    GraspqError
    ├── DeviceError          a device, its simulator or its link failed (drivers)
    ├── ProtocolError        bytes or a message that break a protocol (ValueError)
    ├── ConfigError          a setting given by a user is wrong (ValueError)
    ├── QualityError         a grasp that cannot be scored (ValueError)
    └── LinkError            the Zenoh network: sessions, queries, services (RuntimeError)
"""

from __future__ import annotations


class GraspqError(Exception):
    """The root of every error graspq raises on purpose."""


class DeviceError(GraspqError):
    """A device, its simulator or its transport failed; the text names the device and the step."""


class ProtocolError(GraspqError, ValueError):
    """Bytes from a device or a graspq message that do not follow their protocol."""


class ConfigError(GraspqError, ValueError):
    """A setting a user gave (flag, file, run-time params) is wrong; the text names the field."""


class QualityError(GraspqError, ValueError):
    """A grasp that cannot be scored: a malformed description (``GraspInputError``), or a value
    the exact routes could not compute (the hull's checks failed and the search is out of reach)."""


class LinkError(GraspqError, RuntimeError):
    """The Zenoh side: a session that cannot open, a query without a reply, a service gone."""
