"""The tactile service: OptoForce DAQ samples -> ``graspq/<rig>/tactile/forces``, tare on query.

One Forces message per sample of the lead DAQ (the first connected port), carrying the newest
reading of every finger; ``graspq/<rig>/tactile/zero`` tares (``?clear`` removes the tare).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.messages import ENCODING, FINGERS, Forces, pack
from common.service import Service, ServiceConfig, exact_key
from services.tactile import protocol as p
from services.tactile.driver import OptoForceDriver, PortSpec, Sample, TactileError
from services.tactile.simulator import OptoForceSimulator

log = logging.getLogger("graspq.tactile")

STALE_AFTER = 0.1  # s; a finger from another DAQ older than this is left out of a message
ZERO_TIMEOUT = 1.0  # s; per DAQ, for the config ack


@dataclass
class TactileConfig(ServiceConfig):
    """Everything the tactile service needs; see config/tactile.yaml and docs/tactile.md."""

    ports: list[str] = field(default_factory=list)
    channels: int = 4  # channels per DAQ: 4 (one 4-channel DAQ) or 1 (single-channel DAQs)
    # Per port, in ``ports`` order: DAQ channel (1-based) -> finger. Empty: the default map.
    channel_map: list[dict[int, str]] = field(default_factory=list)
    # Counts per newton (Fx, Fy, Fz) keyed by finger or sensor serial; "default" for the rest.
    scale: dict[str, list[float]] = field(default_factory=dict)
    speed: int = 1000
    filter: float = 15
    zero_on_open: bool = True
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
        sim.set_forces({k: v for k, v in config.sim_forces.items() if k in sim.fingers})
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


def main(config: TactileConfig) -> int:
    """Run until stopped; 0 on a clean stop. Bad configuration raises ValueError."""
    check_config(config)
    with contextlib.ExitStack() as stack:
        ports = _make_sims(config, stack) if config.sim else list(config.ports)
        maps = config.channel_map or default_map(config.channels, len(ports))
        svc = stack.enter_context(Service("tactile", config))
        svc.set_device(model="OptoForce DAQ", ports=ports, speed=config.speed, filter=config.filter)

        def on_drop(reason: str, detail: str) -> None:
            svc.counters.drop(reason, detail, log)

        def on_state(index: int, state: str, detail: str) -> None:
            if state in ("lost", "waiting"):
                svc.set_state("degraded", f"port {index} {state}: {detail}")

        driver = OptoForceDriver(
            [PortSpec(url, mapping) for url, mapping in zip(ports, maps, strict=True)],
            speed=config.speed,
            filter=config.filter,
            zero_on_open=config.zero_on_open,
            scales=config.scale,
            open_timeout=None,
            on_drop=on_drop,
            on_state=on_state,
        )
        stack.enter_context(driver)
        svc.add_status("ports", driver.status)
        pub = svc.publisher(svc.keys.forces, drop=True)

        def on_zero(query: zenoh.Query) -> None:
            if not exact_key(query, svc.keys.of("tactile", "zero")):
                return
            clear = "clear" in str(query.parameters)
            try:
                driver.unzero(ZERO_TIMEOUT) if clear else driver.zero(ZERO_TIMEOUT)
            except (TactileError, OSError) as exc:
                log.warning("zero failed: %s", exc)
                query.reply_err(pack({"ok": False, "error": str(exc)}), encoding=zenoh.Encoding(ENCODING))
                return
            svc.counters.inc("zeroed")
            log.info("tare %s", "removed" if clear else "set")
            query.reply(query.key_expr, pack({"ok": True, "zero": not clear}),
                        encoding=zenoh.Encoding(ENCODING))  # fmt: skip

        svc.declare(svc.session.declare_queryable(svc.keys.of("tactile", "zero"), on_zero))
        merger = _Merger()
        n_ports = len(ports)
        while not svc.stop.is_set():
            samples = driver.read_all(timeout=0.1)
            lead = next((i for i in range(n_ports) if driver.connected(i)), None)
            for sample in samples:
                svc.counters.inc("received")
                merger.add(sample)
                if sample.port != lead:
                    continue
                msg = merger.message(sample)
                if msg is None:
                    svc.counters.drop("sensor_error", "no finger without an error", log)
                    continue
                svc.publish(pub, msg)
            if lead is not None and all(driver.connected(i) for i in range(n_ports)):
                svc.set_state("running")
            elif lead is None:
                svc.set_state("degraded", "no DAQ connected")
    return 0
