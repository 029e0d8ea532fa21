"""Robot backends, registered by name (see base.py)."""
