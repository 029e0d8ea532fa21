"""Config of the live view."""

from __future__ import annotations

import ipaddress

from pydantic import Field, model_validator

from bunny import keys
from bunny.service import ServiceConfig


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


class ViewConfig(ServiceConfig):
    host: str = Field(default="127.0.0.1", description="Address the WebSocket server binds (loopback by default)")
    port: int = Field(default=8765, ge=0, le=65535, description="Its port (Foxglove's usual 8765; 0: any free one)")
    expose: bool = Field(default=False, description=(
        "Allow a host other than loopback. The Foxglove protocol has no authentication: whoever reaches the "
        "port sees every channel and may call every control (episodes, arm init, clutch, e-stop and its "
        "release, haptics calibration). Give tls_cert_file and tls_key_file for wss://"))
    tls_cert_file: str = Field(default="", description="PEM certificate: serve wss:// only (with tls_key_file)")
    tls_key_file: str = Field(default="", description="PEM PKCS#8 key of tls_cert_file")
    key_exprs: list[str] = Field(default_factory=lambda: [keys.DATA], description="Streams shown (as the recorder's)")
    rate_hz: float = Field(default=20.0, gt=0, le=200, description=(
        "Most messages a second per stream sent to a viewer: the latest wins, the rest are skipped"))
    max_streams: int = Field(default=256, ge=1, description="Most distinct streams shown (any session can publish "
                             "a key: the rest are counted and left out)")
    backlog_messages: int = Field(default=256, ge=16, description=(
        "Messages queued per viewer; a viewer that does not read loses the oldest (the SDK's backlog)"))
    request_timeout_s: float = Field(default=2.0, gt=0, le=30, description="How long a control waits for the service")
    controls: bool = Field(default=True, description="Offer the operator controls as Foxglove services")

    @model_validator(mode="after")
    def _exposure(self) -> ViewConfig:
        if not is_loopback(self.host) and not self.expose:
            raise ValueError(f"host {self.host} is not loopback: the view would show every stream and offer "
                             "the operator controls to anyone who reaches it; set expose=true to mean it "
                             "(and tls_cert_file/tls_key_file for wss://)")
        if bool(self.tls_cert_file) != bool(self.tls_key_file):
            raise ValueError("tls_cert_file and tls_key_file go together")
        return self
