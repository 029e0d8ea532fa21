"""The umbrella command: ``bunny <command> [options]``."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

USAGE = """usage: bunny <command> [options]

services (each also runs alone; see --help of each):
  router     Zenoh router for the bunny bus (the zenoh wheel ships no zenohd)
  monitor    which services are alive, their state, counters and loop timing

tools:
  demo       start the router and every service that exists, exercise the bus, print a summary
  bench      benchmarks: 'bunny bench codec' and 'bunny bench bus'
  schemas    regenerate schemas/ (JSON Schemas and the key table) or --check them
  models     export the generated robot models (MJCF, URDF) to a folder
"""


def _commands() -> dict[str, Callable[[list[str]], int]]:
    # Imported lazily: each command pulls in only what it needs.
    def router(argv: list[str]) -> int:
        from bunny_services.router.service import cli
        return cli(argv)

    def monitor(argv: list[str]) -> int:
        from bunny_services.monitor.service import cli
        return cli(argv)

    def demo(argv: list[str]) -> int:
        from bunny_services.demo import cli
        return cli(argv)

    def bench(argv: list[str]) -> int:
        from bunny.bench import cli
        return cli(argv)

    def schemas(argv: list[str]) -> int:
        from bunny.schemagen import cli
        return cli(argv)

    def models(argv: list[str]) -> int:
        from bunny.robots.export import cli
        return cli(argv)

    return {"router": router, "monitor": monitor, "demo": demo, "bench": bench,
            "schemas": schemas, "models": models}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not args or args[0] in ("-h", "--help", "help"):
        print(USAGE, end="")
        return 0
    command = commands.get(args[0])
    if command is None:
        print(f"bunny: unknown command {args[0]!r}\n\n{USAGE}", file=sys.stderr, end="")
        return 2
    return command(args[1:])


if __name__ == "__main__":
    sys.exit(main())
