"""``bunny group``: several services as components of one process, on one Zenoh session.

``bunny group pose-bridge,hand-retarget,arm-control --connect tcp/127.0.0.1:7447`` runs the
control path in one program: what pose-bridge publishes reaches hand-retarget and arm-control
through Zenoh's in-process path (no socket, no transport thread), while each service keeps its
own config, liveliness token, stats and loops, and every one of them still runs alone as
``bunny <service>``. Settings: ``--set KEY=VALUE`` applies to every member, ``--set-for
SERVICE:KEY=VALUE`` and ``--config-for SERVICE:FILE`` to one; the members' bus settings must
agree (they share the session).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any

from bunny import exitreport
from bunny.service import ConfigError, Service, ServiceConfig, config_from_args, main_group
from bunny_services.registry import BY_NAME
from bunny_services.tools.up import by_service


def service_class(name: str) -> type[Service[Any]]:
    """The Service subclass that ``bunny <name>`` runs (found in its registry module)."""
    info = BY_NAME.get(name)
    if info is None or name == "router":
        raise ConfigError(f"unknown service {name!r} (one of {', '.join(n for n in BY_NAME if n != 'router')})")
    module = importlib.import_module(info.module)
    for value in vars(module).values():
        if isinstance(value, type) and issubclass(value, Service) and getattr(value, "name", None) == name:
            return value
    raise ConfigError(f"{info.module} defines no service named {name!r}")


def members_from_args(args: argparse.Namespace) -> list[tuple[type[Service[Any]], ServiceConfig]]:
    names = [n for n in args.services.split(",") if n]
    try:
        sets = by_service(args.set_for, "--set-for", "KEY=VALUE")
        files = by_service(args.config_for, "--config-for", "FILE")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    for name in {*sets, *files} - set(names):
        raise ConfigError(f"--set-for/--config-for name {name!r}, which is not in the group {names}")
    members = []
    for name in names:
        cls = service_class(name)
        if len(files.get(name, [])) > 1:
            raise ConfigError(f"one --config-for {name} at most")
        own = argparse.Namespace(**{**vars(args), "set": [*args.set, *sets.get(name, [])],
                                    "config": files[name][0] if name in files else None})
        members.append((cls, config_from_args(cls.config_model, own)))
    return members


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bunny group", description=__doc__.splitlines()[0])
    parser.add_argument("services", help="comma-separated services, e.g. pose-bridge,hand-retarget,arm-control")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="a setting for every member (repeatable)")
    parser.add_argument("--set-for", metavar="SERVICE:KEY=VALUE", action="append", default=[],
                        help="a setting for one member (repeatable)")
    parser.add_argument("--config-for", metavar="SERVICE:FILE", action="append", default=[],
                        help="a member's YAML config file")
    parser.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append", help="Zenoh endpoint to connect to")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", help="Zenoh endpoint to listen on")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--log-format", choices=["text", "json"])
    parser.add_argument("--robot", metavar="NAME_OR_FILE", help="the robot, for every member")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        members = members_from_args(args)
        return main_group(members)
    except ConfigError as exc:
        print(f"bunny group: {exc}", file=sys.stderr)
        exitreport.write(False, "ConfigError: " + " ".join(str(exc).split()))
        return 2


if __name__ == "__main__":
    sys.exit(cli())
