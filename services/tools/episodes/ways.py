"""Demonstrations that take two ways to the same place, found and, on request, made to take one.

A 7-joint arm reaches one hand pose in many ways, and arm-control follows the hand from where the
arm is, so a joint at a symmetric point can turn either way for the same task: the scripted
pick-place turns the right forearm (joint 5) by about +4 or −3.1 rad to hold the hand palm-in,
decided by a hundredth of a radian of noise at the start (the home, joints 1, 3, 5 and 7 at 0,
is the arm's mirror point). A policy that regresses actions (ACT without its VAE, any L1/L2
policy) averages the two ways into one that is neither (docs/policies.md has what it cost).
Recorded from a start 0.1 rad off that point (robot-driver's ``sim.home_q_rad``), every
demonstration takes the same way.

A joint's *turn* in an episode is its largest excursion from where it started (signed). A state
column turns both ways when at least two episodes turn it by more than ``TWO_WAYS_RAD`` each way.
``--turn JOINT=+|-`` keeps the episodes that turn it that way (pure logic, no bus).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: A turn this large [rad] either way in at least two episodes each: two ways, said by the export
TWO_WAYS_RAD = 1.0

Turn = tuple[str, int]  # (state column, +1 or -1)


def parse_turn(spec: str) -> Turn:
    """``right/joint5=-`` -> ``("right/joint5", -1)``."""
    name, sep, sign = spec.rpartition("=")
    if not sep or not name or sign not in ("+", "-"):
        raise ValueError(f"--turn {spec!r}: expected JOINT=+ or JOINT=- (e.g. right/joint5=-)")
    return name, 1 if sign == "+" else -1


def turns_rad(state: np.ndarray) -> np.ndarray:
    """Each column's turn in ``state`` (N, D): its signed largest excursion from its first value, (D,)."""
    d = np.asarray(state, dtype=float) - state[:1]
    return d[np.argmax(np.abs(d), axis=0), np.arange(d.shape[1])]


def sign_name(sign: int) -> str:
    return "+" if sign > 0 else "−"


@dataclass
class Ways:
    """Each exported episode's turn of every state column, to say which columns turn both ways."""

    names: list[str] = field(default_factory=list)
    turns: list[np.ndarray] = field(default_factory=list)  # per episode, (len(names),)

    def add(self, state: np.ndarray, names: Sequence[str]) -> None:
        if not self.names:
            self.names = list(names)
        self.turns.append(turns_rad(state))

    def warnings(self) -> list[str]:
        if not self.turns:
            return []
        t = np.stack(self.turns)
        out = []
        for j, name in enumerate(self.names):
            plus, minus = t[:, j][t[:, j] > TWO_WAYS_RAD], t[:, j][t[:, j] < -TWO_WAYS_RAD]
            if len(plus) >= 2 and len(minus) >= 2:
                out.append(f"{name} turns two ways: + in {len(plus)} episodes (by {plus.min():.1f} to "
                           f"{plus.max():.1f} rad), − in {len(minus)} (by {-minus.max():.1f} to {-minus.min():.1f}); a "
                           f"policy that regresses actions averages them into neither: --turn {name}=+ or "
                           f"--turn {name}=- keeps one (or record from a start off the arm's mirror point: "
                           "docs/policies.md)")
        return out


def check_turns(turns: Sequence[Turn], names: Sequence[str]) -> None:
    for name, _ in turns:
        if name not in names:
            raise KeyError(f"--turn {name}: no such state column; the state's: {', '.join(names)}")


def wrong_way(turns: Sequence[Turn], state: np.ndarray, names: Sequence[str]) -> str | None:
    """Why an episode (its state (N, D), columns ``names``) does not turn as ``turns`` ask (None: it does)."""
    per_column = turns_rad(state)
    for name, sign in turns:
        t = float(per_column[list(names).index(name)])
        if t * sign <= 0:
            return f"{name} turned {sign_name(int(np.sign(t) or -sign))} by {abs(t):.2f} rad (--turn {name}=" \
                   f"{'+' if sign > 0 else '-'} keeps those that turn {sign_name(sign)})"
    return None
