"""Operator wrists -> robot ee targets: initialisation modes, engage, clutch, filtering, jumps.

Pure logic (numpy in, numpy out). Per side, an *anchor* fixes the mapping

    p_t = p_ref_robot + s · R0ᵀ (p_w − p_ref_human)          (robot world: x forward, z up)
    R_t = (R0ᵀ R_w R_w0ᵀ R0) · R_ee0                          (wrist rotation since the anchor)

``R0`` is the gravity-aligned human frame (a yaw: the heading of the wrists' wrist→finger axis
in the horizontal plane), ``s`` the motion scale. The modes differ in the reference points:

| mode | p_ref_human | p_ref_robot | R0 from |
| --- | --- | --- | --- |
| align_separately | this wrist | this ee | this wrist |
| align_center | midpoint of both wrists | midpoint of both ees | both (averaged) |
| align_left / align_right | that wrist | that side's ee | that wrist |

so in align_center the ee midpoint follows the wrist midpoint and each ee keeps the operator's
offset from it; in align_left the right ee keeps the operator's right-from-left offset.
Engaging needs both wrists tracked and held within ``stable_radius_m`` for ``stable_hold_s``.
A clutch release, a re-found hand or a confirmed wrist jump re-anchors that side at the current
wrist and the current command (``p_ref = current``), so the robot never jumps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np

from bunny.frames import rot_z, rotation_angle, slerp
from bunny.messages import SIDES, InitMode, Side

from .config import Teleop

State = Literal["idle", "waiting", "engaged", "paused"]


def yaw_frame(R_world_wrist: list[np.ndarray]) -> np.ndarray:
    """Gravity-aligned frame: rotation about world z by the mean heading of the wrists' z axes
    (wrist -> middle finger) projected on the horizontal plane (their x axes where z is vertical)."""
    h = np.zeros(2)
    for R in R_world_wrist:
        v = R[:2, 2] if np.linalg.norm(R[:2, 2]) > 0.3 else R[:2, 0]
        n = np.linalg.norm(v)
        if n > 1e-6:
            h += v / n
    yaw = float(np.arctan2(h[1], h[0])) if np.linalg.norm(h) > 1e-6 else 0.0
    return rot_z(yaw)


class WristFilter:
    """Low-pass (position) and slerp (rotation) filter with jump rejection for one wrist."""

    def __init__(self, cfg: Teleop) -> None:
        self.cfg = cfg
        self.T: np.ndarray | None = None  # filtered pose
        self._last_raw: np.ndarray | None = None
        self._jump_count = 0
        self._jump_ref: np.ndarray | None = None

    def reset(self) -> None:
        self.T, self._last_raw, self._jump_count, self._jump_ref = None, None, 0, None

    def update(self, T_raw: np.ndarray) -> tuple[np.ndarray | None, str]:
        """Returns (filtered pose or None, event) with event in ok | first | jump | rejumped."""
        if self.T is None or self._last_raw is None:
            self.T, self._last_raw = T_raw.copy(), T_raw.copy()
            return self.T, "first"
        c = self.cfg
        moved = np.linalg.norm(T_raw[:3, 3] - self._last_raw[:3, 3])
        turned = rotation_angle(self._last_raw[:3, :3].T @ T_raw[:3, :3])
        if moved > c.jump_m or turned > c.jump_rad:
            # a jump: hold; if the wrist stays at the new place, accept it there (re-anchored)
            ref = self._jump_ref
            if ref is not None and np.linalg.norm(T_raw[:3, 3] - ref[:3, 3]) <= c.jump_m \
                    and rotation_angle(ref[:3, :3].T @ T_raw[:3, :3]) <= c.jump_rad:
                self._jump_count += 1
            else:
                self._jump_count = 1
            self._jump_ref = T_raw.copy()
            if self._jump_count >= c.jump_confirm_frames:
                self.reset()
                self.T, self._last_raw = T_raw.copy(), T_raw.copy()
                return self.T, "rejumped"
            return None, "jump"
        self._jump_count, self._jump_ref = 0, None
        self._last_raw = T_raw.copy()
        T = np.eye(4)
        T[:3, 3] = self.T[:3, 3] + c.filter_pos_alpha * (T_raw[:3, 3] - self.T[:3, 3])
        T[:3, :3] = slerp(self.T[:3, :3], T_raw[:3, :3], c.filter_rot_alpha)
        self.T = T
        return T, "ok"


@dataclass
class Anchor:
    p_ref_robot: np.ndarray
    p_ref_human: np.ndarray
    R0: np.ndarray
    R_w0: np.ndarray
    R_ee0: np.ndarray
    scale: float

    def target(self, T_w: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.p_ref_robot + self.scale * self.R0.T @ (T_w[:3, 3] - self.p_ref_human)
        T[:3, :3] = self.R0.T @ T_w[:3, :3] @ self.R_w0.T @ self.R0 @ self.R_ee0
        return T


class EventKind(StrEnum):
    """What the state machine reports (arm-control logs each and counts it, ``events/<kind>``)."""

    TRACKING_LOST = "tracking_lost"
    JUMP_REJECTED = "jump_rejected"
    REANCHORED_AFTER_JUMP = "reanchored_after_jump"
    ENGAGED = "engaged"


@dataclass(frozen=True)
class Event:
    kind: EventKind
    side: Side | None = None  # None: both arms
    detail: str = ""

    def __str__(self) -> str:
        text = self.kind.replace("_", " ")
        return (f"{self.side}: " if self.side else "") + text + (f" ({self.detail})" if self.detail else "")


@dataclass
class TeleopOutput:
    """Per side: the target (None: hold) and whether this arm is in its start-up phase."""

    targets: dict[Side, np.ndarray | None]
    startup: dict[Side, bool]
    events: list[Event] = field(default_factory=list)


class TeleopMapper:
    """The init / engage / clutch state machine over both wrists."""

    def __init__(self, cfg: Teleop) -> None:
        self.cfg = cfg
        self.filters = {s: WristFilter(cfg) for s in SIDES}
        self.state: State = "idle"
        self.mode: InitMode | None = None
        self.scale = cfg.motion_scale
        self.anchors: dict[Side, Anchor] = {}
        self.startup: dict[Side, bool] = {s: True for s in SIDES}
        self._window_start: tuple[float, dict[Side, np.ndarray]] | None = None
        self._reanchor: set[Side] = set()
        self._tracked: dict[Side, bool] = {s: False for s in SIDES}
        if cfg.auto_init_mode is not None:
            self.request_init(cfg.auto_init_mode, cfg.motion_scale)

    # -- requests (any time)
    def request_init(self, mode: InitMode, motion_scale: float | None = None) -> None:
        """(Re-)initialise: the arms hold until the operator holds still, then engage in ``mode``."""
        self.mode = mode
        if motion_scale is not None:
            self.scale = motion_scale
        self.state = "waiting"
        self._window_start = None
        self.anchors.clear()

    def set_clutch(self, engaged: bool) -> str:
        if not engaged:
            if self.state == "engaged":
                self.state = "paused"
            return self.state
        if self.state == "paused":
            self.state = "engaged"
            self._reanchor = set(SIDES)
        return self.state

    def reanchor_all(self) -> None:
        """The arms moved under another source (a policy): re-anchor both sides at the next frame."""
        self._reanchor = set(SIDES)

    def mark_reached(self, side: Side) -> None:
        self.startup[side] = False

    # -- per frame
    def update(self, t_s: float, wrists: dict[Side, np.ndarray | None],
               T_world_ee: dict[Side, np.ndarray]) -> TeleopOutput:
        """``wrists[side]``: the operator wrist pose in the world, None if untracked.
        ``T_world_ee[side]``: the ee pose of the arm's current command."""
        events: list[Event] = []
        filtered: dict[Side, np.ndarray | None] = {}
        for side in SIDES:
            T = wrists.get(side)
            if T is None:
                if self._tracked[side]:
                    events.append(Event(EventKind.TRACKING_LOST, side))
                self._tracked[side] = False
                self.filters[side].reset()
                filtered[side] = None
                continue
            if not self._tracked[side]:
                self._reanchor.add(side)  # found again: continue from here, without a jump
                self._tracked[side] = True
            Tf, ev = self.filters[side].update(T)
            if ev == "jump":
                events.append(Event(EventKind.JUMP_REJECTED, side))
            elif ev == "rejumped":
                events.append(Event(EventKind.REANCHORED_AFTER_JUMP, side))
                self._reanchor.add(side)
            filtered[side] = Tf
        targets: dict[Side, np.ndarray | None] = {s: None for s in SIDES}
        if self.state == "waiting":
            self._wait_for_stable(t_s, filtered, T_world_ee, events)
        if self.state == "engaged":
            for side in SIDES:
                Tw = filtered[side]
                if Tw is None:
                    continue
                if side in self._reanchor and side in self.anchors:
                    a = self.anchors[side]
                    Te = T_world_ee[side]
                    self.anchors[side] = Anchor(Te[:3, 3].copy(), Tw[:3, 3].copy(), a.R0, Tw[:3, :3].copy(),
                                                Te[:3, :3].copy(), a.scale)
                    self._reanchor.discard(side)
                targets[side] = self.anchors[side].target(Tw)
        return TeleopOutput(targets, dict(self.startup), events)

    def _wait_for_stable(self, t_s: float, filtered: dict[Side, np.ndarray | None],
                         T_world_ee: dict[Side, np.ndarray], events: list[Event]) -> None:
        if any(filtered[s] is None for s in SIDES):
            self._window_start = None
            return
        now = {s: filtered[s][:3, 3].copy() for s in SIDES}  # type: ignore[index]
        if self._window_start is None or any(
                np.linalg.norm(now[s] - self._window_start[1][s]) > self.cfg.stable_radius_m for s in SIDES):
            self._window_start = (t_s, now)
            return
        if t_s - self._window_start[0] < self.cfg.stable_hold_s:
            return
        self._engage({s: filtered[s] for s in SIDES}, T_world_ee)  # type: ignore[misc]
        events.append(Event(EventKind.ENGAGED, detail=str(self.mode)))

    def _engage(self, W: dict[Side, np.ndarray], E: dict[Side, np.ndarray]) -> None:
        mode = self.mode
        if mode == "align_center":
            R0 = yaw_frame([W["left"][:3, :3], W["right"][:3, :3]])
            ph = (W["left"][:3, 3] + W["right"][:3, 3]) / 2
            pr = (E["left"][:3, 3] + E["right"][:3, 3]) / 2
            refs = {s: (pr, ph, R0) for s in SIDES}
        elif mode in ("align_left", "align_right"):
            lead: Side = "left" if mode == "align_left" else "right"
            R0 = yaw_frame([W[lead][:3, :3]])
            refs = {s: (E[lead][:3, 3], W[lead][:3, 3], R0) for s in SIDES}
        else:
            refs = {s: (E[s][:3, 3], W[s][:3, 3], yaw_frame([W[s][:3, :3]])) for s in SIDES}
        self.anchors = {s: Anchor(refs[s][0].copy(), refs[s][1].copy(), refs[s][2], W[s][:3, :3].copy(),
                                  E[s][:3, :3].copy(), self.scale) for s in SIDES}
        self._reanchor.clear()
        self.startup = {s: True for s in SIDES}
        self.state = "engaged"
