"""compose.yaml parses and runs each service with the documented command and router address."""

from __future__ import annotations

from pathlib import Path

import yaml

from common.cli import COMMANDS

ROOT = Path(__file__).resolve().parent.parent


def test_compose_declares_router_and_four_services() -> None:
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"router", "hand", "tactile", "tracker", "quality"}
    assert "scouting/multicast/enabled:false" in " ".join(services["router"]["command"])
    for name in ("hand", "tactile", "tracker", "quality"):
        command = services[name]["command"]
        assert command[:2] == ["graspq", name]
        assert command[1] in COMMANDS
        assert services[name]["environment"]["GRASPQ_CONNECT"].startswith("tcp/")
    assert (ROOT / "config" / "quality.yaml").is_file()
