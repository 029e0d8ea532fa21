"""Wiring: liveliness and stats from the bus into the health table, printed periodically."""

from __future__ import annotations

import json
import threading
import time

from bunny import keys
from bunny.service import Service, main
from bunny_services.monitor.config import MonitorConfig
from bunny_services.monitor.health import HealthTable, render_table


class Monitor(Service[MonitorConfig]):
    """Prints which bunny services are alive, their state, problem counters and loop timing."""

    name = "monitor"
    runs_any_robot = True  # it knows nothing of the robot
    config_model = MonitorConfig

    def start(self) -> None:
        self.table = HealthTable(stale_after_s=self.config.stale_after_s)
        self.bus.watch_alive(keys.ALL_ALIVE, self.table.on_alive)
        self.bus.subscribe(keys.ALL_STATS, lambda r: self.table.on_stats(r.msg, time.monotonic()))

    def run(self, stop: threading.Event) -> None:
        t_end = None if self.config.duration_s is None else time.monotonic() + self.config.duration_s
        while True:
            period = self.config.print_period_s
            if t_end is not None:
                period = max(0.0, min(period, t_end - time.monotonic()))
            if stop.wait(period):
                break
            self._print()
            if t_end is not None and time.monotonic() >= t_end:
                missing = sorted(set(self.config.expect) - self.table.alive_services())
                if missing:
                    self.log.error("expected services not alive: %s", ", ".join(missing))
                    self.exit_code = 1
                break

    def _print(self) -> None:
        rows = self.table.rows(time.monotonic())
        if self.config.output == "jsonl":
            print(json.dumps({"stamp_ns": time.time_ns(), "services": rows}), flush=True)
        else:
            print(render_table(rows) + "\n", flush=True)

    def gauges(self) -> dict[str, float]:
        return {"services_alive": float(len(self.table.alive_services()))}


def cli(argv: list[str] | None = None) -> int:
    return main(Monitor, argv)
