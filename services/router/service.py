"""Wiring: a router-mode Zenoh session that reports who is connected."""

from __future__ import annotations

import zenoh

from bunny.service import Service, main
from bunny_services.router.config import RouterConfig


class Router(Service[RouterConfig]):
    """Routes all bunny traffic between client sessions; publishes its own stats."""

    name = "router"
    runs_any_robot = True  # it knows nothing of the robot
    config_model = RouterConfig

    def start(self) -> None:
        if self.config.bus.mode != "router":
            raise ValueError(f"the router service needs bus.mode=router, got {self.config.bus.mode}")
        self.log.info("listening on %s", ", ".join(self.config.bus.listen or []) or "(from the Zenoh config)")

    def gauges(self) -> dict[str, float]:
        transports = list(self.bus.session.info.transports())
        count = {kind: 0 for kind in ("client", "peer", "router")}
        for t in transports:
            if t.whatami == zenoh.WhatAmI.CLIENT:
                count["client"] += 1
            elif t.whatami == zenoh.WhatAmI.PEER:
                count["peer"] += 1
            else:
                count["router"] += 1
        return {f"sessions/{kind}": float(n) for kind, n in count.items()}


def cli(argv: list[str] | None = None) -> int:
    return main(Router, argv)
