"""pose-bridge: Vision Pro hand tracking (gRPC client) -> HandTrackingFrame on the bus; and a simulated Vision Pro."""

import os

# gRPC's C core logs routine events (a GOAWAY when the headset restarts) at INFO on stderr,
# bypassing our logging; the service logs those itself. Set GRPC_VERBOSITY to see them.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
