"""``graspq tactile``: flags and config file -> TactileConfig -> the tactile service."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import file_path, load_yaml
from services.tactile.service import TactileConfig, check_config
from services.tactile.service import main as service_main


def _vector(text: str, flag: str) -> tuple[str, list[float]]:
    """``NAME=a,b,c`` (or a bare number for every axis of the default) -> (name, [a, b, c])."""
    name, sep, values = text.partition("=")
    if not sep:
        name, values = "default", text
    try:
        vec = [float(v) for v in values.split(",")]
    except ValueError:
        raise ValueError(f"{flag}: {text!r} is not NAME=X,Y,Z") from None
    if len(vec) == 1:
        vec = vec * 3
    if len(vec) != 3:
        raise ValueError(f"{flag}: {text!r} needs three numbers")
    return name, vec


def _sign(text: str) -> tuple[str, float]:
    """``NAME=-1`` (or a bare -1 / +1 for the default) -> (name, sign)."""
    name, sep, value = text.partition("=")
    if not sep:
        name, value = "default", text
    try:
        return name, float(value)
    except ValueError:
        raise ValueError(f"--sign: {text!r} is not NAME=+1 or NAME=-1") from None


def load_file(path: str, source: str = "--config") -> dict[str, Any]:
    """The tactile section of a YAML file (the whole file if it has no ``tactile`` key)."""
    section = load_yaml(path, source, section="tactile")
    known = set(TactileConfig.__dataclass_fields__) - {"zenoh", "stop"}
    unknown = sorted(set(section) - known)
    if unknown:
        raise ValueError(f"--config: unknown field {unknown[0]!r} in {path!r}")
    return dict(section)


def build(args: argparse.Namespace) -> TactileConfig:
    fields: dict[str, Any] = {}
    config_path, source = file_path(args.config, "GRASPQ_TACTILE_CONFIG")
    if config_path:
        fields.update(load_file(config_path, source))
    for name in ("channels", "speed", "filter"):
        value = getattr(args, name)
        if value is not None:
            fields[name] = value
    if args.port:
        fields["ports"] = list(args.port)
    if args.scale:
        fields["scale"] = dict(_vector(s, "--scale") for s in args.scale)
    if args.sign:
        fields["sign"] = dict(_sign(s) for s in args.sign)
    if args.tare_threshold is not None:
        fields["tare_threshold"] = args.tare_threshold
    if args.state_file is not None:
        fields["state_file"] = args.state_file
    if args.sim:
        fields["sim"] = True
    if args.sim_force:
        fields["sim_forces"] = dict(_vector(s, "--sim-force") for s in args.sim_force)
    if args.sim_noise is not None:
        fields["sim_noise"] = args.sim_noise
    if args.no_zero:
        fields["zero_on_open"] = False
    fields.update(common_config(args))
    try:
        config = TactileConfig(**fields)
    except TypeError as exc:
        raise ValueError(f"--config: {exc}") from None
    if config.channel_map:
        config.channel_map = [{int(k): v for k, v in m.items()} for m in config.channel_map]
    check_config(config)
    return config


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="graspq tactile", description="OptoForce fingertip forces -> Zenoh")
    ap.add_argument("--port", action="append", help="serial URL of a DAQ, repeatable")
    ap.add_argument("--channels", type=int, help="channels per DAQ: 4 (default) or 1")
    ap.add_argument("--speed", type=int, help="sample rate in Hz: 1000 (default), 333, 100, 30, 10")
    ap.add_argument("--filter", type=float, help="DAQ low-pass in Hz: 0, 500, 150, 50, 15, 5, 1.5")
    ap.add_argument("--scale", action="append", metavar="KEY=SX,SY,SZ", help="counts/N per finger or serial")
    ap.add_argument(
        "--sign", action="append", metavar="KEY=+1|-1", help="DAQ force -> published force, per finger or serial (-1)"
    )
    ap.add_argument("--no-zero", action="store_true", help="do not tare when a port opens")
    ap.add_argument("--tare-threshold", type=float, help="N: never tare on open above this load (0.5)")
    ap.add_argument("--state-file", help="JSON file keeping the tare offsets ('' for none)")
    ap.add_argument("--config", help="YAML file (config/tactile.yaml); flags override it")
    ap.add_argument("--sim", action="store_true", help="run an in-process simulated DAQ on a pty")
    ap.add_argument("--sim-force", action="append", metavar="FINGER=FX,FY,FZ", help="sim load (N)")
    ap.add_argument("--sim-noise", type=float, help="sim force noise std (N)")
    add_common_args(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    config = parse_or_exit(parser(), build, argv)
    return run(service_main, config)


if __name__ == "__main__":
    sys.exit(main())
