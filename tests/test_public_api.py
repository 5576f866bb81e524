"""The public face (``import graspq``) and the one exception tree under ``GraspqError``."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import common
import graspq
import services
from common.errors import ConfigError, DeviceError, GraspqError, LinkError, ProtocolError, QualityError

#: every module of graspq but the entry points (importing a __main__ would run it)
ALL_MODULES = [
    m.name
    for package in (common, services)
    for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
    if not m.name.endswith("__main__")
]


def test_every_public_name_is_there_documented() -> None:
    for name in graspq.__all__:
        value = getattr(graspq, name)
        assert value is not None, name
        if callable(value):
            assert inspect.getdoc(value), f"graspq.{name} has no docstring"


def test_every_exception_graspq_defines_is_under_the_root() -> None:
    outside = []
    for module_name in ALL_MODULES:
        module = importlib.import_module(module_name)
        for name, value in vars(module).items():
            if (
                inspect.isclass(value)
                and issubclass(value, BaseException)
                and value.__module__ == module_name
                and not issubclass(value, GraspqError)
            ):
                outside.append(f"{module_name}.{name}")
    assert not outside, outside


def test_the_branches_keep_their_built_in_bases() -> None:
    """``except ValueError`` around a protocol, config or quality error still catches it."""
    for branch in (ProtocolError, ConfigError, QualityError):
        assert issubclass(branch, ValueError) and issubclass(branch, GraspqError)
    assert issubclass(LinkError, RuntimeError) and issubclass(DeviceError, GraspqError)
    from common.messages import MessageError
    from services.hand.driver import BusFault
    from services.tracker.driver import NoResponse

    assert issubclass(MessageError, ProtocolError)
    assert issubclass(BusFault, DeviceError) and issubclass(BusFault, OSError)
    assert issubclass(NoResponse, DeviceError) and issubclass(NoResponse, TimeoutError)


@pytest.mark.core
def test_evaluate_through_the_facade_and_its_input_error() -> None:
    """Three contacts around a sphere pressing inward close the grasp; a bad mu names the field."""
    contacts = [
        {"position": [0.03, 0.0, 0.0], "force": [-1.0, 0.0, 0.0]},
        {"position": [-0.015, 0.026, 0.0], "force": [0.5, -0.866, 0.0]},
        {"position": [-0.015, -0.026, 0.0], "force": [0.5, 0.866, 0.0]},
        {"position": [0.0, 0.0, 0.03], "force": [0.0, 0.0, -1.0]},
    ]
    out = graspq.evaluate({"mu": 0.5, "edges": 6, "contacts": contacts})
    assert out["unit"]["q_lrw"] > 0 and out["unit"]["force_closure"]
    with pytest.raises(graspq.GraspInputError, match="mu") as caught:
        graspq.evaluate({"mu": -1, "edges": 6, "contacts": contacts})
    assert isinstance(caught.value, GraspqError) and isinstance(caught.value, ValueError)
