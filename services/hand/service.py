"""The hand service: Allegro v4 over CAN -> ``graspq/<rig>/hand/joints``; targets and servo over Zenoh.

Safety policy (docs/hand.md): torques are zeroed and the servo turned off on shutdown, on any
driver fault, when the client has seen no Zenoh router for the grace ``router_loss_s`` (the last
target is held until then, so a short outage keeps the grasp), and (if set) when no target or
servo put came for ``target_timeout_s``. Turning the servo on again needs a new put. Commands
are size-capped and served at most ``command_rate_hz`` a second, the latest winning. When the
process dies, :mod:`services.hand.guardian` zeroes the hand.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import zenoh

from common.errors import ConfigError
from common.messages import Joints, pack
from common.service import Service, ServiceConfig

from .control import MAX_PAYLOAD, HandControl, TargetError, load_settings, parse_servo
from .driver import AllegroDriver, JointSet
from .heartbeat import HANG_TIMEOUT_S, Heartbeat
from .simulator import AllegroSimulator

log = logging.getLogger(__name__)

#: the python-can backends that reach a CAN bus through an adapter, a kernel socket or a host
#: process (the IP-multicast backend is left out: graspq's traffic stays on its own links), as far
#: as the installed python-can has them
CAN_BACKENDS = (
    "canalystii", "cantact", "etas", "gs_usb", "iscan", "ixxat", "kvaser", "neousys", "neovi", "nican", "nixnet",
    "pcan", "robotell", "seeedstudio", "serial", "slcan", "socketcan", "socketcand", "systec", "usb2can", "vector",
    "virtual",
)  # fmt: skip
INTERFACES = tuple(name for name in CAN_BACKENDS if name in can.interfaces.VALID_INTERFACES)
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
    router_loss_s: float = 10.0  # grace: the last target is held this long without a router (client mode)
    target_timeout_s: float = 0.0  # > 0: servo off when no target/servo put for this long
    slcan_sleep_s: float = 0.0  # python-can waits this long after opening an slcan port
    command_rate_hz: float = 100.0  # targets (and servo puts) served per second; the latest wins
    guardian: bool = True  # `graspq hand` runs under the dead-man guardian (services/hand/guardian.py)
    guarded_by: int | None = None  # set by the guardian in its child: the guardian's pid
    heartbeat_fd: int | None = None  # set by the guardian in its child: the pipe its loop beats on
    hang_timeout_s: float = HANG_TIMEOUT_S  # the guardian kills a service silent this long (0: never)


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
    if not (config.hang_timeout_s == 0 or 0.5 <= config.hang_timeout_s <= 60):
        raise ValueError(f"--hang-timeout: must be 0 (never) or 0.5..60 s, got {config.hang_timeout_s:g}")
    if config.router_loss_s <= 0:
        raise ValueError("--router-loss: must be positive")
    if not 1.0 <= config.command_rate_hz <= 1000.0:
        raise ValueError(f"--command-rate: must be 1..1000 per second, got {config.command_rate_hz:g}")
    if config.target_timeout_s < 0:
        raise ValueError("--target-timeout: must not be negative")
    if config.slcan_sleep_s < 0:
        raise ValueError("--slcan-sleep: must not be negative")
    try:
        load_settings(config.poses)
    except ConfigError as exc:
        raise ValueError(f"--poses: {exc}") from None


def bus_kwargs(config: HandConfig, interface: str) -> dict[str, Any]:
    """Extra python-can arguments for ``interface`` (the driver and the guardian open the same bus)."""
    kwargs: dict[str, Any] = {}
    if interface == "slcan":
        kwargs["sleep_after_open"] = config.slcan_sleep_s
    return kwargs


def make_driver(config: HandConfig, interface: str, channel: str) -> AllegroDriver:
    return AllegroDriver(
        interface,
        channel,
        config.bitrate,
        config.device_id,
        period_ms=config.period_ms,
        watchdog_periods=config.watchdog_periods,
        bus_kwargs=bus_kwargs(config, interface),
    )


class _Bookkeeper:
    """Copies driver counters into the service's, sets the state, applies the liveness policy."""

    def __init__(self, svc: Service, driver: AllegroDriver, control: HandControl, config: HandConfig):
        self.svc, self.driver, self.control, self.config = svc, driver, control, config
        self._seen: dict[str, int] = {}
        self._no_router_since: float | None = None
        self._last_outage_s: float | None = None
        self.last_command = time.monotonic()
        self._next = 0.0
        self._side_checked = False

    def tick(self) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + _BOOKKEEPING_S
        for name, value in list(self.driver.counters.items()):
            delta = value - self._seen.get(name, 0)
            if delta <= 0:
                continue
            self._seen[name] = value
            if name in DROP_REASONS:
                self.svc.counters.drop(name, "CAN frame dropped", log, n=delta)
            elif name == "received":
                self.svc.counters.inc("received", delta)
            else:
                self.svc.counters.inc(f"can_{name}", delta)
        info = self.driver.info
        if info is not None and not self._side_checked:
            self._side_checked = True
            self.svc.set_device(**info.as_dict())
            if self.config.hand is not None and self.config.hand != info.side:
                log.warning("--hand %s but the hand reports %s", self.config.hand, info.side)
        self._liveness(now)
        self.svc.set_state(*self._state(now))

    def _state(self, now: float) -> tuple[str, str]:
        """``running`` only while the driver is healthy and no fault holds the servo off;
        otherwise the driver's state, or ``degraded`` with the reason. Holding through a router
        outage is running (the hand is fine); the detail and ``liveness`` give the countdown."""
        if self.driver.state != "running":
            return self.driver.state, self.driver.detail
        fault = self.control.fault
        if fault is not None and not self.driver.servo_on:
            return "degraded", f"servo off after {fault}; put servo on to resume"
        if self._no_router_since is not None:
            lost = now - self._no_router_since
            if self.driver.servo_on:
                safe_in = max(0.0, self.config.router_loss_s - lost)
                return "running", f"no Zenoh router for {lost:.1f} s: holding the target, servo off in {safe_in:.1f} s"
            return "running", f"no Zenoh router for {lost:.1f} s"
        return "running", ""

    def _liveness(self, now: float) -> None:
        if self.svc.connected():
            if self._no_router_since is not None:
                self._last_outage_s = now - self._no_router_since
                log.info("Zenoh router back after %.1f s", self._last_outage_s)
            self._no_router_since = None
        elif self._no_router_since is None:
            self._no_router_since = now
            self.svc.counters.inc("router_lost")
            log.warning("no Zenoh router: holding the target for %.1f s", self.config.router_loss_s)
        servo = self.control.servo_requested or self.driver.servo_on
        if not servo:
            return
        if self._no_router_since is not None and now - self._no_router_since >= self.config.router_loss_s:
            lost = now - self._no_router_since
            log.warning("no Zenoh router for %.1f s: torque zeroed, servo off", lost)
            self.svc.counters.inc("servo_off_router_lost")
            self.control.go_safe(f"router lost for {lost:.1f} s")
        elif self.config.target_timeout_s > 0 and now - self.last_command >= self.config.target_timeout_s:
            quiet = now - self.last_command
            log.warning("no target or servo command for %.1f s: torque zeroed, servo off", quiet)
            self.svc.counters.inc("servo_off_target_timeout")
            self.control.go_safe(f"no command for {quiet:.1f} s")

    def status(self) -> dict[str, Any]:
        """The grace countdowns for status: how long without a router or a command, and in how
        many seconds the servo goes off if nothing changes (None: no countdown running)."""
        now = time.monotonic()
        since = self._no_router_since
        lost = None if since is None else now - since
        quiet = now - self.last_command
        countdown: list[float] = []
        if self.driver.servo_on or self.control.servo_requested:
            if lost is not None:
                countdown.append(self.config.router_loss_s - lost)
            if self.config.target_timeout_s > 0:
                countdown.append(self.config.target_timeout_s - quiet)
        return {
            "router": since is None,
            "router_lost_s": lost,
            "last_outage_s": self._last_outage_s,
            "router_grace_s": self.config.router_loss_s,
            "command_age_s": quiet,
            "target_timeout_s": self.config.target_timeout_s or None,
            "servo_off_in_s": max(0.0, min(countdown)) if countdown else None,
        }


class _Commands:
    """Latest-wins mailbox for the hand's command keys, served by one thread at a bounded rate.

    A Zenoh callback only swaps the payload into its slot, so a flood costs each sample a few
    microseconds and never the control loop; a payload replaced before it was served is counted
    as ``rate_limited_<name>``. Each key is served at most ``rate_hz`` times a second.
    """

    def __init__(self, svc: Service, rate_hz: float) -> None:
        self.svc = svc
        self.interval = 1.0 / rate_hz
        self._cond = threading.Condition()
        self._handlers: dict[str, Callable[[bytes], None]] = {}
        self._pending: dict[str, bytes] = {}
        self._due: dict[str, float] = {}
        self._thread = threading.Thread(target=self._run, name="hand-commands", daemon=True)

    def add(self, name: str, handler: Callable[[bytes], None]) -> Callable[[zenoh.Sample], None]:
        """Register ``handler`` for ``name``; returns the Zenoh callback that feeds it."""
        self._handlers[name] = handler
        self._due[name] = 0.0

        def offer(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with self._cond:
                replaced = name in self._pending
                self._pending[name] = payload
                self._cond.notify()
            if replaced:
                self.svc.counters.drop(f"rate_limited_{name}", "a newer command replaced it before it was served", log)

        return offer

    def start(self) -> _Commands:
        self._thread.start()
        return self

    def join(self) -> None:
        with self._cond:
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _next(self) -> tuple[str, bytes] | None:
        """Wait for a pending command whose key is due (at most 0.1 s); servo before target."""
        with self._cond:
            while not self.svc.stop.is_set():
                now = time.monotonic()
                due = [n for n in self._handlers if n in self._pending and self._due[n] <= now]
                if due:
                    name = due[0]
                    return name, self._pending.pop(name)
                waits = [self._due[n] - now for n in self._pending]
                self._cond.wait(min([0.1, *waits]))
        return None

    def _run(self) -> None:
        while (item := self._next()) is not None:
            name, payload = item
            self._due[name] = time.monotonic() + self.interval
            try:
                self._handlers[name](payload)
            except Exception as exc:  # a command that raises is a bad input, never a dead service
                self.svc.counters.drop(f"callback_error_{name}", f"{type(exc).__name__}: {exc}"[:200], log)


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
            svc.add_status("guardian_pid", lambda: config.guarded_by)  # None: no dead-man guardian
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
    commands = _Commands(svc, config.command_rate_hz)

    def on_target(payload: bytes) -> None:
        res = control.request_target(payload)
        if res.accepted:
            svc.counters.inc("targets")
            if res.clamped:
                svc.counters.inc("targets_clamped")
        else:
            svc.counters.drop("bad_target", res.reason, log)
        result_pub.put(pack(res.as_dict()))

    def on_servo(payload: bytes) -> None:
        try:
            on = parse_servo(payload)
        except TargetError as exc:
            svc.counters.drop("bad_servo", str(exc), log)
            return
        svc.counters.inc("servo_on" if on else "servo_off")
        control.request_servo(on)

    def arrived(offer: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            book.last_command = time.monotonic()
            offer(sample)

        return handler

    svc.add_status("control", control.status)
    svc.add_status("liveness", book.status)
    svc.add_status("period_ms", lambda: config.period_ms)
    # servo first: _Commands serves due keys in the order they were added
    servo_cb, target_cb = arrived(commands.add("servo", on_servo)), arrived(commands.add("target", on_target))
    svc.subscribe(keys.of("hand", "servo"), servo_cb, name="servo", max_bytes=MAX_PAYLOAD)
    svc.subscribe(keys.of("hand", "target"), target_cb, name="target", max_bytes=MAX_PAYLOAD)
    commands.start()
    heartbeat = Heartbeat(config.heartbeat_fd)
    try:
        while not svc.stop.is_set():
            # before the step: a servo-on request is counted as holding before it can apply torque
            heartbeat.beat(driver.servo_on or control.servo_requested)
            js = control.run_once(0.05)
            if js is not None:
                _publish(svc, pub, driver, js)
            book.tick()
    finally:
        log.info("hand: stopping (zero torques, servo off, period 0)")
        driver.close()  # first: the hand is safe before anything else winds down
        commands.join()
    return 0


def _publish(svc: Service, pub: zenoh.Publisher, driver: AllegroDriver, js: JointSet) -> None:
    status: dict[str, Any] = {"servo": driver.servo_on}
    if js.status is not None:
        status.update(js.status.as_dict())
        status["servo_on_reported"] = status.pop("servo_on")
    if js.palm_temperature is not None:
        status["palm_temperature"] = js.palm_temperature
    temps = None
    if js.temperature is not None and np.all(np.isfinite(js.temperature)):
        temps = [float(t) for t in js.temperature]
    svc.publish(pub, Joints(js.stamp, js.seq, [float(x) for x in js.position], temps, status))
