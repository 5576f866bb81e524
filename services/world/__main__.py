"""``graspq world``: the simulated rig's devices on ptys, an object in the hand, ground truth."""

from __future__ import annotations

import argparse
import sys

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import load_yaml
from services.world.scenario import ScenarioError
from services.world.scenario import load as load_scenario
from services.world.world import WorldConfig
from services.world.world import main as world_main


def build(args: argparse.Namespace) -> WorldConfig:
    if args.scenario:
        load_yaml(args.scenario, "--scenario")  # a missing or malformed file: the one error every command gives
    try:
        load_scenario(args.scenario)  # check it before any device is made
    except ScenarioError as exc:
        raise ValueError(str(exc)) from None
    return WorldConfig(**common_config(args), scenario=args.scenario, ready_file=args.ready_file, seed=args.seed)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="graspq world", description=__doc__)
    p.add_argument("--scenario", help="scenario YAML (default config/scenarios/paper.yaml)")
    p.add_argument("--ready-file", help="write the device paths here as JSON once they exist")
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    add_common_args(p)
    return run(world_main, parse_or_exit(p, build, argv))


if __name__ == "__main__":
    sys.exit(main())
