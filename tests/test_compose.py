"""compose.yaml parses, runs each service with the documented command and router address, and
secures the router: credentials made first, zenohd with login and access control, one role each."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from common import security
from common.cli import COMMANDS
from common.router import parse

ROOT = Path(__file__).resolve().parent.parent
SERVICES = ("hand", "tactile", "tracker", "quality")


def compose() -> dict[str, Any]:
    return dict(yaml.safe_load((ROOT / "compose.yaml").read_text()))


def test_compose_declares_router_credentials_and_four_services() -> None:
    services = compose()["services"]
    assert set(services) == {"credentials", "router", *SERVICES}
    assert "scouting/multicast/enabled:false" in " ".join(services["router"]["command"])
    for name in SERVICES:
        command = services[name]["command"]
        assert command[:2] == ["graspq", name]
        assert command[1] in COMMANDS
        assert services[name]["environment"]["GRASPQ_CONNECT"].startswith("tcp/")
    assert (ROOT / "config" / "quality.yaml").is_file()


def test_compose_runs_the_router_with_login_and_access_control() -> None:
    data = compose()
    services = data["services"]
    init = services["credentials"]
    assert init["command"][:2] == ["graspq", "router"]
    args = parse(init["command"][2:])  # the flags are the router's own: a typo fails here
    assert args.init_only and not args.no_auth and args.secrets == "/secrets"
    assert init["restart"] == "no" and not init["depends_on"]
    assert "graspq-secrets:/secrets" in init["volumes"] and "graspq-secrets" in data["volumes"]
    router = services["router"]
    command = router["command"]
    assert command[command.index("-c") + 1] == f"/secrets/{security.ROUTER_CONFIG}"
    assert router["depends_on"]["credentials"]["condition"] == "service_completed_successfully"
    assert "graspq-secrets:/secrets:ro" in router["volumes"]


def test_each_service_logs_in_as_its_own_role() -> None:
    services = compose()["services"]
    for name in SERVICES:
        assert name in security.DEVICE_ROLES
        assert services[name]["environment"]["GRASPQ_ZENOH_CONFIG"] == f"/secrets/{name}.json5"
        assert "graspq-secrets:/secrets:ro" in services[name]["volumes"]
        assert "router" in services[name]["depends_on"]
