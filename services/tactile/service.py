"""The tactile service: OptoForce DAQ samples -> ``graspq/<rig>/tactile/forces``, tare on query.

One Forces message per sample of the lead DAQ (the first connected port), carrying the newest
reading of every finger, as the force the fingertip applies (the driver's sign turns the DAQ's
force-on-the-sensor around); ``graspq/<rig>/tactile/zero`` tares (``?clear`` removes the tare).
The tare is the host's (services/tactile/tare.py): kept in a state file, never taken under load.
A press that reads as a pull for a while means a wrong ``sign``: status says so and names it.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common.messages import ENCODING, FINGERS, Forces, pack
from common.service import Service, ServiceConfig, exact_key
from services.tactile import protocol as p
from services.tactile.driver import DAQ_SIGN, OptoForceDriver, PortSpec, Sample, check_axes, check_sign
from services.tactile.simulator import OptoForceSimulator
from services.tactile.tare import TARE_MIN_SAMPLES, TARE_WINDOW, HostTare, default_state_file

log = logging.getLogger("graspq.tactile")

STALE_AFTER = 0.1  # s; a finger from another DAQ older than this is left out of a message
#: a reading this strong (N) that points into the dome ...
SIGN_CHECK_FORCE = 0.5
#: ... more than this far from +z (deg; the dome reading is trusted to 75 deg, so this is the
#: mirror of that cone: a press read with the wrong sign) ...
SIGN_CHECK_ANGLE = 105.0
#: ... for this long (s) means the sign is wrong: a dome cannot pull on what it touches
SIGN_CHECK_TIME = 0.2
LOOP_ERROR_PAUSE = 0.1  # s; after an unexpected error in the publish loop, before the next try


@dataclass
class TactileConfig(ServiceConfig):
    """Everything the tactile service needs; see config/tactile.yaml and docs/tactile.md."""

    ports: list[str] = field(default_factory=list)
    channels: int = 4  # channels per DAQ: 4 (one 4-channel DAQ) or 1 (single-channel DAQs)
    # Per port, in ``ports`` order: DAQ channel (1-based) -> finger. Empty: the default map.
    channel_map: list[dict[int, str]] = field(default_factory=list)
    # Counts per newton (Fx, Fy, Fz) keyed by finger or sensor serial; "default" for the rest.
    scale: dict[str, list[float]] = field(default_factory=dict)
    # DAQ force (on the sensor) -> published force (by the fingertip), keyed like ``scale``: -1
    # (the default, docs/hardware.md) or +1; ``axes`` optionally a 3x3 axis map per key as well.
    sign: dict[str, float] = field(default_factory=lambda: {"default": DAQ_SIGN})
    axes: dict[str, list[list[float]]] = field(default_factory=dict)
    speed: int = 1000
    filter: float = 15
    # Tare when a port opens, but only while every sensor reads under tare_threshold (N) against
    # the stored offsets; otherwise the stored offsets are kept.
    zero_on_open: bool = True
    tare_threshold: float = 0.5
    # Where the offsets are kept across restarts; None: default_state_file(rig); "": nowhere.
    state_file: str | None = None
    sim: bool = False
    sim_noise: float = 0.0
    sim_forces: dict[str, list[float]] = field(default_factory=dict)


def check_config(config: TactileConfig) -> None:
    """Raise ValueError with one sentence naming the first bad field."""
    if config.channels not in (1, 4):
        raise ValueError(f"channels: must be 1 or 4, got {config.channels!r}")
    speeds = sorted((hz for hz in p.SPEED_CODES if hz), reverse=True)
    if config.speed not in speeds:
        raise ValueError(f"speed: must be one of {speeds} Hz, got {config.speed!r}")
    filters = sorted(p.FILTER_CODES, reverse=True)
    if config.filter not in filters:
        raise ValueError(f"filter: must be one of {filters} Hz, got {config.filter!r}")
    if not config.sim and not config.ports:
        raise ValueError("ports: give at least one --port (or --sim)")
    if config.channels == 4 and len(config.ports) > 1 and not config.channel_map:
        raise ValueError("channel_map: several 4-channel DAQs need an explicit channel map")
    if config.channel_map and config.ports and len(config.channel_map) != len(config.ports):
        raise ValueError(f"channel_map: {len(config.channel_map)} entries for {len(config.ports)} port(s)")
    seen: set[str] = set()
    for i, mapping in enumerate(config.channel_map):
        for channel, finger in mapping.items():
            if not isinstance(channel, int) or not 1 <= channel <= config.channels:
                raise ValueError(f"channel_map[{i}]: channel {channel!r} is not 1..{config.channels}")
            if finger not in FINGERS:
                raise ValueError(f"channel_map[{i}]: {finger!r} is not one of {FINGERS}")
            if finger in seen:
                raise ValueError(f"channel_map: finger {finger!r} is mapped twice")
            seen.add(finger)
    for key, value in config.scale.items():
        if len(value) != 3 or not all(isinstance(v, int | float) and v > 0 for v in value):
            raise ValueError(f"scale.{key}: expected three positive counts-per-newton values")
    for key, sign in config.sign.items():
        try:
            check_sign(key, sign)
        except ValueError:
            raise ValueError(f"sign.{key}: expected +1 or -1, got {sign!r}") from None
    for key, matrix in config.axes.items():
        try:
            check_axes(key, matrix)
        except ValueError as exc:
            raise ValueError(f"axes.{key}: {str(exc).partition(': ')[2]}") from None
    if isinstance(config.tare_threshold, bool) or not (
        isinstance(config.tare_threshold, int | float) and config.tare_threshold > 0
    ):
        raise ValueError(f"tare_threshold: expected newtons > 0, got {config.tare_threshold!r}")
    if config.sim_noise < 0:
        raise ValueError("sim_noise: must be >= 0")
    if config.channels == 1 and len(config.ports) > len(FINGERS):
        raise ValueError(f"ports: at most {len(FINGERS)} single-channel DAQs")


def default_map(channels: int, n_ports: int) -> list[dict[int, str]]:
    """4-channel DAQ: channels 1-4 = index, middle, ring, thumb; single-channel: one per port."""
    if channels == 4:
        return [dict(enumerate(FINGERS, 1))]
    return [{1: FINGERS[i]} for i in range(n_ports)]


def _make_sims(config: TactileConfig, stack: contextlib.ExitStack) -> list[str]:
    # One DAQ per map entry or port; by default one 4-channel DAQ or one DAQ per finger.
    n = len(config.channel_map) or len(config.ports) or (1 if config.channels == 4 else 4)
    maps = config.channel_map or default_map(config.channels, n)
    urls = []
    for i, mapping in enumerate(maps):
        fingers = [mapping.get(ch, f"unused{ch}") for ch in range(1, config.channels + 1)]
        sim = OptoForceSimulator(
            config.channels,
            fingers=fingers,
            speed=config.speed,
            filter=config.filter,
            serial=f"SIM{i:05d}",
            noise=config.sim_noise,
        )
        stack.enter_context(sim)
        # sim_forces are presses as the fingertip applies them; the DAQ measures the reaction
        loads: dict[str | int, list[float]] = {
            k: [-float(x) for x in v] for k, v in config.sim_forces.items() if k in sim.fingers
        }
        sim.set_forces(loads)
        log.info("simulated %d-channel DAQ on %s", config.channels, sim.url)
        urls.append(sim.url)
    return urls


class _Merger:
    """Keeps the newest reading per finger and builds one Forces message per lead sample."""

    def __init__(self) -> None:
        self.latest: dict[str, tuple[float, tuple[float, float, float], bool, str]] = {}
        self.seq = 0

    def add(self, sample: Sample) -> None:
        for finger, force in sample.forces.items():
            self.latest[finger] = (
                sample.stamp,
                force,
                sample.overload[finger],
                sample.errors[finger],
            )

    def message(self, sample: Sample) -> Forces | None:
        fingers: dict[str, list[float]] = {}
        overload: dict[str, bool] = {}
        errors: dict[str, str] = {}
        stale: list[str] = []
        for finger, (stamp, force, over, error) in self.latest.items():
            if sample.stamp - stamp > STALE_AFTER:
                stale.append(finger)
            elif error:
                errors[finger] = error
            else:
                fingers[finger] = list(force)
                overload[finger] = over
        if not fingers:
            return None
        status: dict[str, Any] = {"counter": sample.counter}
        if errors:
            status["errors"] = errors
        if stale:
            status["stale"] = sorted(stale)
        if sample.lost:
            status["lost"] = sample.lost
        self.seq += 1
        return Forces(sample.stamp, self.seq, fingers, overload, status)


class SignCheck:
    """Flags a finger whose readings point into the dome under load for :data:`SIGN_CHECK_TIME`.

    A dome pushes; it cannot pull on what it touches. A sustained reading more than
    :data:`SIGN_CHECK_ANGLE` from +z is a press read with the wrong sign (or axes): the quality
    service would class every such contact outside the valid region.
    """

    def __init__(self, signs: dict[str, float]) -> None:
        self.signs = signs
        self._since: dict[str, float] = {}
        self.flagged: dict[str, str] = {}
        self._cos = math.cos(math.radians(SIGN_CHECK_ANGLE))

    def sign_of(self, finger: str) -> float:
        return float(self.signs.get(finger, self.signs.get("default", DAQ_SIGN)))

    def add(self, stamp: float, forces: dict[str, tuple[float, float, float]]) -> list[str]:
        """Update with one sample; returns the fingers newly flagged."""
        new = []
        for finger, (x, y, z) in forces.items():
            size = math.sqrt(x * x + y * y + z * z)
            if size < SIGN_CHECK_FORCE:
                self._since.pop(finger, None)
                continue
            if z / size > self._cos:  # a press (or a side load): the sign reads right
                self._since.pop(finger, None)
                if z / size > 0.5:
                    self.flagged.pop(finger, None)
                continue
            start = self._since.setdefault(finger, stamp)
            if stamp - start >= SIGN_CHECK_TIME and finger not in self.flagged:
                angle = math.degrees(math.acos(max(-1.0, min(1.0, z / size))))
                self.flagged[finger] = (
                    f"{finger}: a load of {size:.2f} N reads {angle:.0f} deg from +z (fz {z:+.2f} N),"
                    f" into the dome: check the tactile sign (sign.{finger} in the tactile config, now"
                    f" {self.sign_of(finger):+.0f}; the DAQ reports compression as Fz < 0, so it is -1"
                    " unless the sensor is mounted mirrored)"
                )
                new.append(finger)
        return new


def state_path(config: TactileConfig) -> Path | None:
    if config.state_file == "":
        return None
    return Path(config.state_file) if config.state_file else default_state_file(config.rig)


def main(config: TactileConfig) -> int:
    """Run until stopped; 0 on a clean stop. Bad configuration raises ValueError."""
    check_config(config)
    with contextlib.ExitStack() as stack:
        ports = _make_sims(config, stack) if config.sim else list(config.ports)
        maps = config.channel_map or default_map(config.channels, len(ports))
        svc = stack.enter_context(Service("tactile", config))
        svc.set_device(
            model="OptoForce DAQ", ports=ports, speed=config.speed, filter=config.filter, sign=dict(config.sign)
        )
        tare: HostTare | None = None

        def on_drop(reason: str, detail: str) -> None:
            svc.counters.drop(reason, detail, log)

        def on_state(index: int, state: str, detail: str) -> None:
            if state in ("lost", "waiting"):
                svc.set_state("degraded", f"port {index} {state}: {detail}")
            elif state == "connected" and tare is not None:
                tare.on_connect(index)

        driver = OptoForceDriver(
            [PortSpec(url, mapping) for url, mapping in zip(ports, maps, strict=True)],
            speed=config.speed,
            filter=config.filter,
            zero_on_open=False,  # the host tares (tare.py): the DAQ's zero is taken under any load
            scales=config.scale,
            signs=config.sign,
            axes=config.axes,
            open_timeout=None,
            on_drop=on_drop,
            on_state=on_state,
        )

        def magnitude(finger: str, counts: list[float] | Any) -> float:
            scale = driver.scale_for(finger)
            return math.sqrt(sum((c / s) ** 2 for c, s in zip(counts, scale, strict=True)))

        tare = HostTare(
            threshold=float(config.tare_threshold),
            zero_on_open=config.zero_on_open,
            path=state_path(config),
            apply=driver.set_offsets,
            magnitude=magnitude,
            window=max(TARE_WINDOW, 2 * TARE_MIN_SAMPLES / config.speed),
        )
        signs = SignCheck(dict(config.sign))
        svc.add_status("ports", driver.status)
        svc.add_status("tare", tare.status)
        # named once the state says so (it is set after the loop over a read's samples)
        svc.add_status("sign_check", lambda: dict(signs.flagged) if svc.state != "running" else {})
        stack.enter_context(driver)  # opening may set the state: status has its fields by then
        pub = svc.publisher(svc.keys.forces, drop=True)

        def on_zero(query: zenoh.Query) -> None:
            if not exact_key(query, svc.keys.of("tactile", "zero")):
                return
            assert tare is not None
            clear = "clear" in str(query.parameters)
            if clear:
                tare.clear()
                fingers: list[str] = []
            else:
                fingers = tare.zero()
                if not fingers:
                    error = "no recent samples to tare with (is a DAQ connected?)"
                    log.warning("zero failed: %s", error)
                    query.reply_err(pack({"ok": False, "error": error}), encoding=zenoh.Encoding(ENCODING))
                    return
            svc.counters.inc("zeroed")
            log.info("tare %s%s", "removed" if clear else "set", f" ({', '.join(fingers)})" if fingers else "")
            reply = {"ok": True, "zero": not clear, "fingers": fingers}
            query.reply(query.key_expr, pack(reply), encoding=zenoh.Encoding(ENCODING))

        svc.queryable(svc.keys.of("tactile", "zero"), on_zero, name="zero")
        merger = _Merger()
        n_ports = len(ports)
        while not svc.stop.is_set():
            try:
                _step(svc, driver, tare, signs, merger, pub, n_ports)
            except Exception as exc:  # nothing a device or a library raises ends the service
                svc.counters.drop("loop_error", f"{type(exc).__name__}: {exc}"[:200], log)
                svc.set_state("degraded", f"publish loop error: {type(exc).__name__}")
                svc.wait(LOOP_ERROR_PAUSE)
    return 0


def _step(
    svc: Service,
    driver: OptoForceDriver,
    tare: HostTare,
    signs: SignCheck,
    merger: _Merger,
    pub: zenoh.Publisher,
    n_ports: int,
) -> None:
    """One pass of the publish loop: read, tare, check the sign, publish, set the state."""
    samples = driver.read_all(timeout=0.1)
    lead = next((i for i in range(n_ports) if driver.connected(i)), None)
    for sample in samples:
        svc.counters.inc("received")
        if not tare.add(sample.port, sample.stamp, sample.raw):
            svc.counters.inc("held_for_tare")
            continue
        for finger in signs.add(sample.stamp, sample.forces):
            log.warning("%s", signs.flagged[finger])
        merger.add(sample)
        if sample.port != lead:
            continue
        msg = merger.message(sample)
        if msg is None:
            svc.counters.drop("sensor_error", "no finger without an error", log)
            continue
        svc.publish(pub, msg)
    if lead is not None and all(driver.connected(i) for i in range(n_ports)):
        if signs.flagged:
            svc.set_state("degraded", "; ".join(signs.flagged[f] for f in sorted(signs.flagged)))
        else:
            svc.set_state("running")
    elif lead is None:
        svc.set_state("degraded", "no DAQ connected")
