"""Secure by default: per-role credentials, the router's usrpwd and access-control settings, and
the per-role client config files every service is given with ``--zenoh-config``.

A credentials directory holds ``passwords`` (Zenoh's usrpwd dictionary: ``role:password`` a
line), one ``<role>.json5`` client config per role and ``router.json5`` (the same settings for
``zenohd``). The passwords are made once and kept; the config files are rewritten from them each
time, so a TLS option added later reaches every role. Everything is mode 0600, the folder 0700.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.keys import Keys, check_rig

#: the roles, each a Zenoh username: one per service process, then the people and scripts
DEVICE_ROLES = ("world", "hand", "tactile", "tracker", "quality")
#: tools that run as services of their own: each owns its keys and status, like a device role;
#: ``replay`` also publishes the streams it carries in (the ROS 2 bridge, whose keys lie outside
#: ``graspq/<rig>/``, has no role yet: docs/ros2.md)
TOOL_ROLES = ("recorder", "replay", "ros2", "foxglove")
ROLES = (*DEVICE_ROLES, *TOOL_ROLES, "operator", "viewer")
#: what each tool publishes besides its own keys
TOOL_STREAMS = {
    "recorder": (),
    "foxglove": (),
    "replay": ("hand/joints", "tactile/forces", "tracker/pose", "quality/metrics", "sim/truth"),
    "ros2": ("hand/joints", "tactile/forces", "tracker/pose"),  # `graspq ros2 --in`
}
#: the ROS 2 side of `graspq ros2`, as rmw_zenoh names it: topics under /graspq/... and /tf of any
#: domain, and the graph's liveliness tokens. Only the ros2 role (which ROS nodes on this router
#: log in as) reads and writes them.
ROS_KEYS = ("*/graspq/**", "*/tf/**", "@ros2_lv/**")
PASSWORDS = "passwords"
ROUTER_CONFIG = "router.json5"
#: a password of 32 URL-safe characters (192 bits); never holds the dictionary's ``:``
PASSWORD_BYTES = 24

#: what every role may do: subscribe and receive data, see who is up, read the state services
#: answer with (never a query that acts on a device or changes a parameter)
_READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_READ_EGRESS = [
    "put",
    "delete",
    "reply",
    "declare_subscriber",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
]
#: what a service does on its own keys: publish, answer queries, keep its liveliness token
_OWN_INGRESS = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]


def default_dir(rig: str, env: dict[str, str] | None = None) -> Path:
    """``$XDG_CONFIG_HOME/graspq/<rig>`` (``~/.config/graspq/<rig>`` without it)."""
    env = dict(os.environ) if env is None else env
    base = Path(env.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "graspq" / check_rig(rig)


def _owned(keys: Keys, role: str) -> list[str]:
    """The key expressions a device role publishes and answers on."""
    owned = [keys.of(role, "**"), keys.alive(role)]
    if role == "world":
        owned.append(keys.of("sim", "truth"))
    owned += [f"{keys.root}/{stream}" for stream in TOOL_STREAMS.get(role, ())]
    if role == "ros2":
        owned += ROS_KEYS
    return owned


def _readable_queries(keys: Keys) -> list[str]:
    """Queries that only read: every status, the quality service's latest, history and evaluate."""
    return [keys.status("*"), *(keys.of("quality", name) for name in ("latest", "history", "evaluate"))]


def _commands(keys: Keys) -> tuple[list[str], list[str]]:
    """(puts, queries) that command the rig: the hand, the scene, the quality parameters, the experiment's
    markers, tare, boresight."""
    puts = [keys.of("hand", "target"), keys.of("hand", "servo"), keys.of("sim", "scene"), keys.of("quality", "params"),
            keys.of("experiment", "events")]  # fmt: skip
    queries = [keys.of("tactile", "zero"), keys.of("tracker", "boresight"), keys.of("quality", "params")]
    return puts, queries


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def access_control(rig: str, roles: Iterable[str] = ROLES) -> dict[str, Any]:
    """Zenoh's ``access_control`` block for rig ``rig``: deny by default, then allow per role.

    Subjects are matched by usrpwd username (the role name). Every role reads; each device role
    publishes, answers queries and holds a liveliness token only under its own keys
    (``graspq/<rig>/<role>/**``, ``@alive/<role>``; the world also ``sim/truth``); so do the tool
    roles ``recorder``, ``replay`` and ``ros2``, the latter two also the streams they republish
    (``TOOL_STREAMS``); ``ros2`` also reads and writes the ROS 2 keys (``ROS_KEYS``); ``operator``
    also commands the hand and the scene, changes the quality parameters, tares and boresights;
    ``viewer`` only reads. Zenoh allows a message when a rule's key expression includes the
    message's, so a wildcard query such as ``graspq/<rig>/**`` is refused to every role.
    """
    keys = Keys(rig)
    roles = list(roles)
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise ValueError(f"roles: {unknown[0]!r} is not one of {', '.join(ROLES)}")
    everything = [f"{keys.root}/**", keys.alive("*")]
    puts, queries = _commands(keys)
    rules = [
        _rule("read_ingress", _READ_INGRESS, "ingress", everything),
        _rule("read_egress", _READ_EGRESS, "egress", everything),
        _rule("read_queries", ["query"], "ingress", _readable_queries(keys)),
        _rule("command_puts", ["put"], "ingress", puts),
        _rule("command_queries", ["query"], "ingress", queries),
    ]
    subjects = [{"id": role, "usernames": [role]} for role in roles]
    policies = [{"id": "read", "rules": ["read_ingress", "read_egress", "read_queries"], "subjects": roles}]
    if "ros2" in roles:
        rules.append(_rule("ros_read_ingress", _READ_INGRESS, "ingress", list(ROS_KEYS)))
        rules.append(_rule("ros_read_egress", _READ_EGRESS, "egress", list(ROS_KEYS)))
        policies.append({"id": "ros2_read", "rules": ["ros_read_ingress", "ros_read_egress"], "subjects": ["ros2"]})
    for role in roles:
        if role in DEVICE_ROLES or role in TOOL_ROLES:
            rules.append(_rule(f"{role}_own", _OWN_INGRESS, "ingress", _owned(keys, role)))
            rules.append(_rule(f"{role}_queried", ["query"], "egress", _owned(keys, role)))
            policies.append({"id": role, "rules": [f"{role}_own", f"{role}_queried"], "subjects": [role]})
    if "operator" in roles:
        policies.append({"id": "operator", "rules": ["command_puts", "command_queries"], "subjects": ["operator"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass
class Tls:
    """TLS files: the router's certificate and key, and the CA clients check it against."""

    certificate: Path | None = None
    private_key: Path | None = None
    root_ca: Path | None = None

    def check(self) -> None:
        """ValueError naming the flag when a file is missing or only half the router's pair is given."""
        files = (("--tls-cert", self.certificate), ("--tls-key", self.private_key), ("--tls-ca", self.root_ca))
        for flag, path in files:
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{flag}: no such file {str(path)!r}")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("--tls-cert and --tls-key: give both (the router's certificate and its private key)")


def router_settings_tls(tls: Tls | None) -> dict[str, Any]:
    """The router's TLS listener settings as a config map (empty without a certificate)."""
    if tls is None or tls.certificate is None:
        return {}
    listen = {"listen_certificate": str(tls.certificate), "listen_private_key": str(tls.private_key)}
    return {"transport": {"link": {"tls": listen}}}


def router_settings(directory: Path, rig: str, tls: Tls | None = None) -> dict[str, Any]:
    """The router's usrpwd dictionary, access control and (optional) TLS listener, as a config map."""
    dictionary = str(Path(directory).resolve() / PASSWORDS)
    out: dict[str, Any] = {"transport": {"auth": {"usrpwd": {"dictionary_file": dictionary}}}}
    out["transport"].update(router_settings_tls(tls).get("transport", {}))
    out["access_control"] = access_control(rig)
    return out


def client_settings(role: str, password: str, tls: Tls | None = None) -> dict[str, Any]:
    """The config map a service of ``role`` is given: its usrpwd user and password, and the CA for TLS."""
    transport: dict[str, Any] = {"auth": {"usrpwd": {"user": role, "password": password}}}
    if tls is not None and tls.root_ca is not None:
        transport["link"] = {"tls": {"root_ca_certificate": str(tls.root_ca)}}
    return {"mode": "client", "transport": transport}


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by its owner only, the mode set before any byte lands."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _json5(settings: dict[str, Any], what: str) -> str:
    header = f"// {what}. Written by graspq from {PASSWORDS}; keep it private (mode 0600).\n"
    return header + json.dumps(settings, indent=2) + "\n"


def read_passwords(path: Path) -> dict[str, str]:
    """The usrpwd dictionary ``role:password`` a line; ValueError names a malformed line."""
    out: dict[str, str] = {}
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}: line {number} is not user:password")
        out[user] = password
    return out


@dataclass
class Credentials:
    """A credentials directory made by :func:`prepare`: where each file is."""

    directory: Path
    rig: str
    passwords: dict[str, str] = field(repr=False)
    created: bool = False

    @property
    def dictionary(self) -> Path:
        return self.directory / PASSWORDS

    @property
    def router_config(self) -> Path:
        return self.directory / ROUTER_CONFIG

    def config(self, role: str) -> Path:
        """The client config file of ``role``, for ``--zenoh-config`` or ``GRASPQ_ZENOH_CONFIG``."""
        if role not in ROLES:
            raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
        return self.directory / f"{role}.json5"


def prepare(directory: Path | str, rig: str, tls: Tls | None = None) -> Credentials:
    """Make or complete the credentials directory of ``rig``; rewrite its config files.

    Passwords already in ``directory/passwords`` are kept (a role missing there gets a new one),
    so services keep their configs across router restarts. Returns where everything is.
    """
    check_rig(rig)
    if tls is not None:
        tls.check()
    directory = Path(directory).expanduser()
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    path = directory / PASSWORDS
    passwords = read_passwords(path) if path.exists() else {}
    missing = [role for role in ROLES if role not in passwords]
    for role in missing:
        passwords[role] = secrets.token_urlsafe(PASSWORD_BYTES)
    if missing or not path.exists():
        _write_private(path, "".join(f"{user}:{password}\n" for user, password in passwords.items()))
    os.chmod(path, 0o600)
    creds = Credentials(directory=directory, rig=rig, passwords=passwords, created=bool(missing))
    for role in ROLES:
        what = f"graspq {role} on rig {rig}: give it with --zenoh-config"
        _write_private(creds.config(role), _json5(client_settings(role, passwords[role], tls), what))
    router = {"mode": "router", "scouting": {"multicast": {"enabled": False}}, **router_settings(directory, rig, tls)}
    _write_private(creds.router_config, _json5(router, f"zenohd for rig {rig}: zenohd -c {ROUTER_CONFIG}"))
    return creds
