"""The README's first command runs what exists and ends in a truthful summary."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bunny_demo_starts_every_service_round_trips_frames_and_stops_cleanly() -> None:
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "demo", "--count", "50", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout.strip().splitlines()[-2])  # last line is "demo OK"
    assert {"router", "monitor"} <= set(summary["alive"])
    assert summary["bus"]["received"] == 50 and summary["bus"]["lost"] == 0
    assert all(s["exit_code"] == 0 and s["seconds"] < 2 for s in summary["shutdown"].values())
    assert summary["health"]["router"]["state"] == "running"
