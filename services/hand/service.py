"""The hand service: Allegro v4 over CAN -> ``graspq/<rig>/hand/joints``; targets and servo over Zenoh.

Safety policy (docs/hand.md): torques are zeroed and the servo turned off on shutdown, on any
driver fault, when the client has seen no Zenoh router for ``router_loss_s``, and (if set) when no
target or servo put came for ``target_timeout_s``. Turning the servo on again needs a new put.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from common.messages import Joints, pack
from common.service import Service, ServiceConfig

from .control import ConfigError, HandControl, TargetError, load_settings, parse_servo
from .driver import AllegroDriver
from .simulator import AllegroSimulator

log = logging.getLogger(__name__)

INTERFACES = ("socketcan", "pcan", "kvaser", "slcan", "virtual", "vector", "ixxat", "gs_usb", "usb2can")
#: driver counters that are dropped frames (reported under "dropped" with these reasons)
DROP_REASONS = ("unknown_id", "garbled", "v3", "foreign", "incomplete_set", "remote", "other_device")
_BOOKKEEPING_S = 0.25


@dataclass
class HandConfig(ServiceConfig):
    """Configuration of ``graspq hand`` (flags > environment > file > these defaults)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    device_id: int = 0
    sim: bool = False
    hand: str | None = None  # "right"/"left"; None: trust the hand's L/R byte
    period_ms: int = 3
    poses: str | None = None  # settings YAML (poses, gains, mounts); None: config/hand.yaml
    watchdog_periods: int = 10  # 30 ms: Python host jitter under load reaches 10-20 ms
    router_loss_s: float = 2.0  # servo off after this long without a router (client mode)
    target_timeout_s: float = 0.0  # > 0: servo off when no target/servo put for this long
    slcan_sleep_s: float = 0.0  # python-can waits this long after opening an slcan port


def check_config(config: HandConfig) -> None:
    """Raise ValueError with one sentence naming the first bad field."""
    if config.interface not in INTERFACES:
        raise ValueError(f"--interface: {config.interface!r} is not one of {', '.join(INTERFACES)}")
    if not config.channel:
        raise ValueError("--channel: must not be empty")
    if config.bitrate != 1_000_000:
        raise ValueError(f"--bitrate: the Allegro hand runs at 1000000 bit/s, not {config.bitrate}")
    if not 0 <= config.device_id <= 3:
        raise ValueError(f"--device-id: must be 0..3, got {config.device_id}")
    if config.hand not in (None, "right", "left"):
        raise ValueError(f"--hand: must be right or left, got {config.hand!r}")
    if not 1 <= config.period_ms <= 20:
        raise ValueError(f"period_ms: must be 1..20 ms, got {config.period_ms}")
    if config.watchdog_periods < 2:
        raise ValueError("--watchdog-periods: must be at least 2")
    if config.router_loss_s <= 0:
        raise ValueError("--router-loss: must be positive")
    if config.target_timeout_s < 0:
        raise ValueError("--target-timeout: must not be negative")
    if config.slcan_sleep_s < 0:
        raise ValueError("--slcan-sleep: must not be negative")
    try:
        load_settings(config.poses)
    except ConfigError as exc:
        raise ValueError(f"--poses: {exc}") from None


def make_driver(config: HandConfig, interface: str, channel: str) -> AllegroDriver:
    bus_kwargs: dict[str, Any] = {}
    if interface == "slcan":
        bus_kwargs["sleep_after_open"] = config.slcan_sleep_s
    return AllegroDriver(
        interface,
        channel,
        config.bitrate,
        config.device_id,
        period_ms=config.period_ms,
        watchdog_periods=config.watchdog_periods,
        bus_kwargs=bus_kwargs,
    )


class _Bookkeeper:
    """Copies driver counters into the service's, mirrors state, applies the liveness policy."""

    def __init__(self, svc: Service, driver: AllegroDriver, control: HandControl, config: HandConfig):
        self.svc, self.driver, self.control, self.config = svc, driver, control, config
        self._seen: dict[str, int] = {}
        self._no_router_since: float | None = None
        self.last_command = time.monotonic()
        self._next = 0.0
        self._side_checked = False

    def tick(self) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + _BOOKKEEPING_S
        for name, value in list(self.driver.counts.items()):
            delta = value - self._seen.get(name, 0)
            if delta <= 0:
                continue
            self._seen[name] = value
            if name in DROP_REASONS:
                for _ in range(delta):
                    self.svc.counters.drop(name, "CAN frame dropped", log)
            elif name == "received":
                self.svc.counters.inc("received", delta)
            else:
                self.svc.counters.inc(f"can_{name}", delta)
        self.svc.set_state(self.driver.state, self.driver.detail)
        info = self.driver.info
        if info is not None and not self._side_checked:
            self._side_checked = True
            self.svc.set_device(**info.as_dict())
            if self.config.hand is not None and self.config.hand != info.side:
                log.warning("--hand %s but the hand reports %s", self.config.hand, info.side)
        self._liveness(now)

    def _liveness(self, now: float) -> None:
        if self.svc.connected():
            self._no_router_since = None
        elif self._no_router_since is None:
            self._no_router_since = now
        servo = self.control.servo_requested or self.driver.servo_on
        if not servo:
            return
        if self._no_router_since is not None and now - self._no_router_since >= self.config.router_loss_s:
            log.warning("no Zenoh router for %.1f s: servo off", now - self._no_router_since)
            self.svc.counters.inc("servo_off_router_lost")
            self.control.request_servo(False, "router lost")
        elif self.config.target_timeout_s > 0 and now - self.last_command >= self.config.target_timeout_s:
            log.warning("no target or servo command for %.1f s: servo off", now - self.last_command)
            self.svc.counters.inc("servo_off_target_timeout")
            self.control.request_servo(False, "target timeout")


def main(config: HandConfig) -> int:
    """Run the hand service until stopped; returns the exit code."""
    check_config(config)
    settings = load_settings(config.poses)
    sim: AllegroSimulator | None = None
    interface, channel = config.interface, config.channel
    if config.sim:
        sim = AllegroSimulator(device_id=config.device_id, left=config.hand == "left").start()
        interface, channel = "virtual", sim.channel
    try:
        with Service("hand", config) as svc:
            svc.set_device(interface=interface, channel=channel, device_id=config.device_id, sim=config.sim)
            driver = make_driver(config, interface, channel)
            with driver.open(strict=False):
                control = HandControl(driver, settings, period_s=config.period_ms / 1000.0)
                return _serve(svc, driver, control, config)
    finally:
        if sim is not None:
            sim.close()


def _serve(svc: Service, driver: AllegroDriver, control: HandControl, config: HandConfig) -> int:
    keys = svc.keys
    pub = svc.publisher(keys.joints, drop=True)
    result_pub = svc.publisher(keys.of("hand", "target", "result"))
    book = _Bookkeeper(svc, driver, control, config)

    def on_target(sample: zenoh.Sample) -> None:
        book.last_command = time.monotonic()
        res = control.request_target(sample.payload.to_bytes())
        if res.accepted:
            svc.counters.inc("targets")
            if res.clamped:
                svc.counters.inc("targets_clamped")
        else:
            svc.counters.drop("bad_target", res.reason, log)
        result_pub.put(pack(res.as_dict()))

    def on_servo(sample: zenoh.Sample) -> None:
        book.last_command = time.monotonic()
        try:
            on = parse_servo(sample.payload.to_bytes())
        except TargetError as exc:
            svc.counters.drop("bad_servo", str(exc), log)
            return
        svc.counters.inc("servo_on" if on else "servo_off")
        control.request_servo(on)

    svc.declare(svc.session.declare_subscriber(keys.of("hand", "target"), on_target))
    svc.declare(svc.session.declare_subscriber(keys.of("hand", "servo"), on_servo))
    svc.add_status("control", control.status)
    svc.add_status("period_ms", lambda: config.period_ms)
    while not svc.stop.is_set():
        js = control.run_once(0.05)
        if js is not None:
            status: dict[str, Any] = {"servo": driver.servo_on}
            if js.status is not None:
                status.update(js.status.as_dict())
                status["servo_on_reported"] = status.pop("servo_on")
            if js.palm_temperature is not None:
                status["palm_temperature"] = js.palm_temperature
            temps = None
            if js.temperature is not None and np.all(np.isfinite(js.temperature)):
                temps = [float(t) for t in js.temperature]
            msg = Joints(js.stamp, js.seq, [float(x) for x in js.position], temps, status)
            svc.publish(pub, msg)
        book.tick()
    log.info("hand: stopping (zero torques, servo off, period 0)")
    return 0
