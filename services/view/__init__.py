"""view: the running system, live, in Foxglove (its WebSocket protocol), with operator controls."""
