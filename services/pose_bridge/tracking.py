"""Pure stream logic of pose-bridge: duplicates, tracking loss, staleness, and the frame pipeline.

The app sends ~200 messages/s of which ~90 are new poses; a repeat is byte-identical to the
message before it, so duplicates are found by comparing bytes (before any parsing). The app
never flags tracking loss: before a hand is first seen all its matrices are identity, and while
it is lost its wrist freezes with unchanged joints. A live ARKit hand always moves by at least
float32 noise, so a bit-identical wrist and skeleton across new poses means "not tracked".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bunny.messages import SIDES, HandTrackingFrame, Side
from bunny_services.pose_bridge.config import SanityLimits
from bunny_services.pose_bridge.convert import Rejected, parse, read_update, to_frame

_IDENTITY = np.eye(4)


class Deduplicator:
    """True for a message that differs from the one before it (byte for byte)."""

    def __init__(self) -> None:
        self._last: bytes | None = None

    def is_new(self, raw: bytes) -> bool:
        if raw == self._last:
            return False
        self._last = raw
        return True


class HandTracker:
    """Tracked flag of one hand from its wrist anchor and joints on each new pose."""

    def __init__(self, lost_after_s: float) -> None:
        self._lost_after_ns = int(lost_after_s * 1e9)
        self._key: bytes | None = None
        self._changed_ns = 0

    def update(self, T_avp_wrist: np.ndarray, T_wrist_joints: np.ndarray, stamp_ns: int) -> bool:
        if np.array_equal(T_avp_wrist, _IDENTITY):  # never seen yet (the app's placeholder)
            self._key = None
            return False
        key = T_avp_wrist.tobytes() + T_wrist_joints.tobytes()
        if key != self._key:
            self._key, self._changed_ns = key, stamp_ns
            return True
        return stamp_ns - self._changed_ns <= self._lost_after_ns  # frozen: lost after a while


class StaleWatch:
    """Stale when no new pose arrived for ``stale_after_s`` (also before the first one)."""

    def __init__(self, stale_after_s: float) -> None:
        self._after_ns = int(stale_after_s * 1e9)
        self.last_pose_ns: int | None = None
        self.stale = True

    def on_pose(self, now_ns: int) -> bool:
        """Record a new pose; True if this ends a stale period."""
        self.last_pose_ns = now_ns
        was, self.stale = self.stale, False
        return was

    def check(self, now_ns: int) -> bool:
        """Update the flag from the clock; True if the stream has just become stale."""
        if self.stale or self.last_pose_ns is None:
            return False
        if now_ns - self.last_pose_ns > self._after_ns:
            self.stale = True
            return True
        return False

    def deadline_ns(self) -> int | None:
        """When the stream turns stale if nothing arrives (None: already stale)."""
        if self.stale or self.last_pose_ns is None:
            return None
        return self.last_pose_ns + self._after_ns + 1


class CounterSink(Protocol):
    def inc(self, name: str, n: int = 1) -> None: ...


@dataclass(frozen=True, slots=True)
class Duplicate:
    """A message identical to the previous one (dropped)."""


DUPLICATE = Duplicate()


class FramePipeline:
    """Raw stream messages -> HandTrackingFrame, one per new pose; counts everything it drops.

    Counters: ``messages``, ``duplicates``, ``frames``, ``rejected/<reason>``,
    ``sanitised/rotation``, ``extras_ignored`` (right-hand marker/stylus matrices).
    """

    def __init__(self, limits: SanityLimits, tracking_lost_after_s: float, counters: CounterSink) -> None:
        self.limits = limits
        self.counters = counters
        self.dedup = Deduplicator()
        self.trackers: dict[Side, HandTracker] = {s: HandTracker(tracking_lost_after_s) for s in SIDES}
        self.seq = 0

    def process(self, raw: bytes, receive_stamp_ns: int) -> HandTrackingFrame | Rejected | Duplicate:
        self.counters.inc("messages")
        if not self.dedup.is_new(raw):
            self.counters.inc("duplicates")
            return DUPLICATE
        try:
            update = read_update(parse(raw), self.limits)
            tracked = {s: self.trackers[s].update(getattr(update, s).T_avp_wrist, getattr(update, s).T_wrist_joints,
                                                  receive_stamp_ns) for s in SIDES}
            frame = to_frame(update, seq=self.seq, receive_stamp_ns=receive_stamp_ns,
                             left_tracked=tracked["left"], right_tracked=tracked["right"])
        except Rejected as rejected:
            self.counters.inc(f"rejected/{rejected.reason}")
            return rejected
        except ValueError as exc:  # the message model refused it: never expected after the checks above
            self.counters.inc("rejected/invalid")
            return Rejected("invalid", str(exc)[:500])
        if update.sanitised:
            self.counters.inc("sanitised/rotation", update.sanitised)
        extras = update.left.extras_ignored + update.right.extras_ignored
        if extras:
            self.counters.inc("extras_ignored", extras)
        self.seq += 1
        self.counters.inc("frames")
        return frame
