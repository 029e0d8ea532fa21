"""Config of the router service."""

from __future__ import annotations

from pydantic import Field

from bunny.bus import BusConfig
from bunny.service import ServiceConfig


def _router_bus() -> BusConfig:
    return BusConfig(mode="router", connect=[], listen=["tcp/127.0.0.1:7447"])


class RouterConfig(ServiceConfig):
    """``bus.listen`` is where clients reach it; listen on ``tcp/0.0.0.0:7447`` for other hosts."""

    bus: BusConfig = Field(default_factory=_router_bus)
