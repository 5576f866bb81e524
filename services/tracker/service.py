"""The tracker service: reads the Fastrak and publishes receiver poses over Zenoh.

The object's receiver goes to ``graspq/<rig>/tracker/pose``; each extra receiver named in
``receivers`` (e.g. ``hand: 2``) to ``graspq/<rig>/tracker/<name>``. Boresight is a queryable.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import zenoh

from common.messages import ENCODING, Pose, pack
from common.service import Service, ServiceConfig
from services.tracker import protocol as proto
from services.tracker.driver import FORMATS, ORIENTATIONS, Alignment, FastrakDriver, PortError
from services.tracker.simulator import CYCLES, FastrakSimulator, demo_trajectory

log = logging.getLogger("graspq.tracker")

RESERVED = ("pose", "status", "boresight")
_NAME = re.compile(r"^[a-z0-9_\-]+$")


@dataclass
class TrackerConfig(ServiceConfig):
    """Tracker settings; ``validate`` names the first bad field."""

    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    station: int = 1  # the object's receiver -> graspq/<rig>/tracker/pose
    receivers: dict[str, int] = field(default_factory=dict)  # extra: name -> station
    format: str = "binary"
    orientation: str = "quaternion"
    hemisphere: tuple[float, float, float] = (1.0, 0.0, 0.0)
    alignment: Alignment | None = None
    silence_timeout: float = 0.5
    sim: bool = False  # run the in-process simulator on a pty instead of opening ``port``
    sim_cycle: str = "all"

    def validate(self) -> TrackerConfig:
        if self.station not in proto.STATIONS:
            raise ValueError(f"station: {self.station} is not one of 1-4")
        if not isinstance(self.baud, int) or self.baud <= 0:
            raise ValueError(f"baud: {self.baud!r} must be a positive whole number")
        if self.format not in FORMATS:
            raise ValueError(f"format: {self.format!r} is not one of {', '.join(FORMATS)}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation: {self.orientation!r} is not one of {', '.join(ORIENTATIONS)}")
        if self.sim_cycle not in CYCLES:
            raise ValueError(f"sim_cycle: {self.sim_cycle!r} is not one of {', '.join(CYCLES)}")
        if len(self.hemisphere) != 3:
            raise ValueError("hemisphere: needs 3 numbers (0, 0, 0 = hemisphere tracking)")
        if not self.silence_timeout > 0:
            raise ValueError(f"silence_timeout: {self.silence_timeout} must be positive")
        if not self.sim and not self.port:
            raise ValueError("port: no serial port given (or use --sim)")
        seen = {self.station: "the object (station)"}
        for name, st in self.receivers.items():
            if not _NAME.match(name) or name in RESERVED:
                raise ValueError(
                    f"receivers: name {name!r} must be lower-case letters, digits, '_' or '-' and not "
                    f"one of {', '.join(RESERVED)}"
                )
            if st not in proto.STATIONS:
                raise ValueError(f"receivers.{name}: station {st} is not one of 1-4")
            if st in seen:
                raise ValueError(f"receivers.{name}: station {st} is already used by {seen[st]}")
            seen[st] = name
        return self

    @property
    def stations(self) -> tuple[int, ...]:
        return tuple(sorted({self.station, *self.receivers.values()}))


def fields_from_mapping(data: Mapping[str, Any]) -> dict[str, Any]:
    """Check names and types of file settings; ValueError names the field."""
    allowed = {f.name for f in fields(TrackerConfig)} - {"zenoh", "stop", "rig", "log_level", "sim"}
    out: dict[str, Any] = {}
    for name, value in data.items():
        if name not in allowed:
            raise ValueError(f"config: unknown tracker setting {name!r}")
        if name == "alignment":
            out[name] = None if value is None else _alignment(value)
        elif name == "hemisphere":
            try:
                vals = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                vals = ()
            if len(vals) != 3:
                raise ValueError(f"hemisphere: {value!r} must be 3 numbers")
            out[name] = vals
        elif name == "receivers":
            if not isinstance(value, dict) or not all(isinstance(v, int) for v in value.values()):
                raise ValueError(f"receivers: {value!r} must map names to station numbers")
            out[name] = {str(k): int(v) for k, v in value.items()}
        elif name in ("baud", "station"):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{name}: {value!r} must be a whole number")
            out[name] = value
        elif name == "silence_timeout":
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"silence_timeout: {value!r} must be a number of seconds")
            out[name] = float(value)
        else:
            if not isinstance(value, str):
                raise ValueError(f"{name}: {value!r} must be a string")
            out[name] = value
    return out


def _alignment(value: Any) -> Alignment:
    if not isinstance(value, dict):
        raise ValueError("alignment: must be a mapping with translation_m and rotation_wxyz")
    return Alignment.from_mapping(value)


def main(config: TrackerConfig) -> int:
    """Run the tracker service until stopped; returns the exit code."""
    config.validate()
    with contextlib.ExitStack() as stack:
        port = config.port
        if config.sim:
            sim = stack.enter_context(FastrakSimulator(receivers=config.stations, cycle=config.sim_cycle))
            for st in config.stations:
                sim.set_trajectory(st, demo_trajectory)
            port = sim.path
            log.info("simulated Fastrak on %s", port)
        svc = stack.enter_context(Service("tracker", config))
        keys = {config.station: svc.keys.pose}
        keys.update({st: svc.keys.of("tracker", name) for name, st in config.receivers.items()})
        pubs = {st: svc.publisher(key, drop=True) for st, key in keys.items()}
        driver = FastrakDriver(
            port,
            baud=config.baud,
            stations=config.stations,
            fmt=config.format,
            orientation=config.orientation,
            hemisphere=config.hemisphere,
            alignment=config.alignment,
            silence_timeout=config.silence_timeout,
            on_drop=lambda reason, detail: svc.counters.drop(reason, detail, log),
            on_state=svc.set_state,
            on_error=lambda rec: svc.set_device(last_error=f"{rec.code} {rec.reason}: {rec.echo}"),
        )
        stack.callback(driver.close)
        svc.set_device(
            model="Polhemus Fastrak",
            port=port,
            baud=config.baud,
            sim=config.sim,
            format=config.format,
            orientation=config.orientation,
            items=list(driver.items),
            keys={str(st): key for st, key in keys.items()},
        )
        svc.add_status("driver", lambda: dict(driver.counters))
        names = {name: st for name, st in config.receivers.items()}
        svc.declare(
            svc.session.declare_queryable(
                svc.keys.of("tracker", "boresight"), lambda q: _boresight(q, driver, config.station, names)
            )
        )
        driver.open(required=False)
        seq = dict.fromkeys(keys, 0)
        while not svc.stop.is_set():
            for p in driver.read(0.1):
                svc.counters.inc("received")
                if p.bit_error is not None:
                    svc.set_device(bit_error=p.bit_error)
                msg = Pose(p.stamp, seq[p.station], list(p.position), list(p.orientation), p.station)
                seq[p.station] += 1
                svc.publish(pubs[p.station], msg)
    return 0


def _boresight(query: zenoh.Query, driver: FastrakDriver, default: int, names: dict[str, int]) -> None:
    """``graspq/<rig>/tracker/boresight?station=<n|name>[;reset]``: boresight (or undo) a receiver."""
    enc = zenoh.Encoding(ENCODING)
    if "*" in str(query.key_expr) or not str(query.key_expr).endswith("/tracker/boresight"):
        query.reply_err(f"boresight acts on the device: query it by its exact key, not {query.key_expr}")
        return
    try:
        arg = query.parameters.get("station")
        if arg is None or arg == "":
            st = default
        elif arg in names:
            st = names[arg]
        elif arg.isdigit():
            st = int(arg)
        else:
            raise ValueError(f"station: {arg!r} is not a station number or receiver name")
        reset = "reset" in query.parameters
        if reset:
            driver.unboresight(st)
        else:
            driver.boresight(st)
        log.info("%s station %d", "unboresight" if reset else "boresight", st)
        query.reply(query.key_expr, pack({"ok": True, "station": st, "reset": reset}), encoding=enc)
    except (ValueError, PortError) as exc:
        query.reply_err(pack({"ok": False, "error": str(exc)}), encoding=enc)
