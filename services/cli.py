"""The umbrella command: ``bunny <command> [options]``.

Each entry names ``module`` (which exposes ``cli(argv) -> int``) or ``module:function``; a
command whose package is not installed (not built yet) is simply absent from the list.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Sequence

from bunny import exitreport
from bunny_services import registry

#: command -> (module with a ``cli(argv) -> int``, one-line description)
SERVICES = {s.name: (s.module, s.summary) for s in registry.SERVICES}
TOOLS = {
    "visionpro-sim": ("bunny_services.tools.visionpro_sim.simulator",
                      "a simulated Vision Pro: the app's gRPC stream from scripted hands"),
    "demo": ("bunny_services.tools.demo", "the whole pipeline in simulation, recorded, with a summary"),
    "eval": ("bunny_services.tools.eval.evaluate",
             "the simulated task suite: success, time, ΔQpos, safety; ours vs baseline"),
    "group": ("bunny_services.tools.group",
              "several services in one process, on one Zenoh session (e.g. the control path)"),
    "up": ("bunny_services.tools.up", "run the services as supervised processes (restarted with backoff)"),
    "estop": ("bunny_services.tools.estop:estop_cli",
              "emergency stop: published (every robot-driver obeys) and confirmed"),
    "release": ("bunny_services.tools.estop:release_cli", "release an emergency stop (robot-driver soft-starts)"),
    "control": ("bunny_services.tools.control",
                "who drives: teleop or a policy (arm-control's source), and the clutch that takes over"),
    "bench": ("bunny_services.tools.bench", "benchmarks: 'bunny bench codec' and 'bunny bench bus'"),
    "schemas": ("bunny_services.tools.schemas",
                "regenerate schemas/ and the secure router's access control from the topic table, or --check"),
    "models": ("bunny.robots.export", "export the generated robot models (MJCF, URDF), or list them"),
    "robots": ("bunny.robots.robotcheck", "the robot files: list them, or check one against its URDFs"),
    "record": ("bunny_services.tools.episodes.cli:record_cli",
               "start/stop/discard/mark episodes, with a live status line"),
    "recover": ("bunny_services.tools.episodes.cli:recover_cli",
                "rewrite a valid MCAP from a file cut short (kill -9)"),
    "export": ("bunny_services.tools.episodes.cli:export_cli",
               "episodes -> a training dataset (zarr or LeRobot, 10 Hz by default)"),
    "report": ("bunny_services.tools.episodes.cli:report_cli",
               "per-episode and per-task teleoperation metrics (Table 3)"),
}


def _available(table: dict[str, tuple[str, str]]) -> dict[str, tuple[str, str]]:
    def found(target: str) -> bool:
        try:
            return importlib.util.find_spec(target.partition(":")[0]) is not None
        except ModuleNotFoundError:  # its parent package is not there either
            return False

    return {name: entry for name, entry in table.items() if found(entry[0])}


def usage() -> str:
    def block(table: dict[str, tuple[str, str]]) -> str:
        return "\n".join(f"  {name:<15} {text}" for name, (_, text) in table.items())

    return ("usage: bunny <command> [options]   (bunny <command> --help for its options)\n\n"
            f"services:\n{block(_available(SERVICES))}\n\ntools:\n{block(_available(TOOLS))}\n")


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage(), end="")
        return 0
    entry = _available(SERVICES).get(args[0]) or _available(TOOLS).get(args[0])
    if entry is None:
        print(f"bunny: unknown command {args[0]!r}\n\n{usage()}", file=sys.stderr, end="")
        return 2
    module, _, function = entry[0].partition(":")
    try:
        return int(getattr(importlib.import_module(module), function or "cli")(args[1:]))
    except Exception as exc:  # e.g. an import that fails: the supervisor learns why (a service reports its own)
        exitreport.write(False, exc)
        raise


if __name__ == "__main__":
    sys.exit(main())
