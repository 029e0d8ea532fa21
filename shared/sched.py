"""CPU scheduling of a service's process: real-time for the control path.

On a loaded machine a frame waits in the run queue at every hop (pose-bridge, router,
hand-retarget or arm-control, router, robot-driver) behind batch work such as the recorder's
file writing. Linux real-time scheduling (``SCHED_RR``) lets a woken control-path process
preempt every normal one at once. The policy is set on the main thread before the bus opens, so
every thread the service creates afterwards (Zenoh's, the service loop's) inherits it.

It is a deployment choice (``bunny up --realtime``, the systemd units, docker-compose), not a
default: real-time processes take all the CPU they want, so the control path's demand (about
1.1 cores with the simulated robot at the app's rates) must leave room for the rest, or the
recorder and the others starve. Real-time is best effort: without the privilege (root,
``CAP_SYS_NICE``, or an ``RLIMIT_RTPRIO`` at least the priority: systemd's ``LimitRTPRIO=``,
docker's ``ulimits: rtprio``) the service warns and runs at normal priority. The kernel's
real-time throttling (by default 95 % of each second) keeps a runaway real-time process from
locking the machine.
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Policy = Literal["normal", "rr", "fifo"]
_POLICIES: dict[str, int] = {"normal": os.SCHED_OTHER, "rr": os.SCHED_RR, "fifo": os.SCHED_FIFO}
_NAMES = {**{v: k for k, v in _POLICIES.items()}, os.SCHED_BATCH: "batch", os.SCHED_IDLE: "idle"}


class Scheduling(BaseModel):
    """How the kernel schedules the service's process."""

    model_config = ConfigDict(extra="forbid")

    policy: Policy = Field(default="normal", description="normal (SCHED_OTHER), rr (SCHED_RR) or fifo (SCHED_FIFO): "
                           "real-time ones preempt every normal process when they wake")
    priority: int = Field(default=10, ge=1, le=99, description="real-time priority (rr, fifo): "
                          "a higher one preempts a lower one")
    nice: int = Field(default=0, ge=-20, le=19, description="niceness (normal): below 0, a larger share of the CPU "
                      "than other processes and sooner preemption when woken")

    def describe(self) -> str:
        if self.policy == "normal":
            return "normal" if self.nice == 0 else f"normal nice {self.nice}"
        return f"{self.policy} {self.priority}"


def apply_scheduling(sched: Scheduling, log: logging.Logger) -> bool:
    """Set the calling thread's policy (inherited by the threads it creates); False, with a
    warning, when the kernel refuses it."""
    if sched.policy == "normal" and sched.nice == 0:
        return True
    try:
        if sched.policy == "normal":
            os.setpriority(os.PRIO_PROCESS, 0, sched.nice)  # Linux: the calling thread's
        else:
            os.sched_setscheduler(0, _POLICIES[sched.policy], os.sched_param(sched.priority))
    except OSError as exc:
        if sched.policy == "normal":
            log.warning("scheduling (%s) refused: %s; running at nice 0 (needs root, CAP_SYS_NICE or "
                        "RLIMIT_NICE >= %d)", sched.describe(), exc.strerror or exc, 20 - sched.nice)
        else:
            log.warning("real-time scheduling (%s) refused: %s; running at normal priority "
                        "(needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= %d: deploy/README.md)",
                        sched.describe(), exc.strerror or exc, sched.priority)
        return False
    log.info("scheduling: %s", sched.describe())
    return True


def process_scheduling(pid: int) -> dict[str, int]:
    """How many threads of a running process have each policy: ``{"rr 10": 14, "normal": 1}``
    (threads started before the policy was set keep theirs); empty when it cannot be read."""
    counts: dict[str, int] = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return counts
    for task in tasks:
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            policy, rt_priority, nice = int(fields[38]), int(fields[37]), int(fields[16])  # stat fields 41, 40, 19
        except (OSError, IndexError, ValueError):
            continue  # a thread that just ended
        if policy in (os.SCHED_OTHER, os.SCHED_BATCH, os.SCHED_IDLE):
            name = _NAMES[policy] if nice == 0 else f"{_NAMES[policy]} nice {nice}"
        else:
            name = f"{_NAMES.get(policy, str(policy))} {rt_priority}"
        counts[name] = counts.get(name, 0) + 1
    return counts


def lower_this_thread() -> None:
    """The calling thread (and what it starts from now on) to normal priority: background work
    of a real-time service, such as generating and compiling a solver, yields to everyone."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if os.getpriority(os.PRIO_PROCESS, 0) < 0:
        os.setpriority(os.PRIO_PROCESS, 0, 0)  # (this thread's: Linux niceness is per thread)


def run_at_normal_priority(command: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess[Any]:
    """``subprocess.run`` with the child at normal priority, whatever the caller's: a real-time
    service's compiler (a minute of gcc per arm solver) must not inherit ``SCHED_RR`` and hold
    a core against everything else. The child is started from a helper thread that lowered its
    own policy first (a fork copies the forking thread's; lowering needs no privilege)."""
    result: list[subprocess.CompletedProcess[Any]] = []
    error: list[BaseException] = []

    def spawn() -> None:
        try:
            lower_this_thread()
            result.append(subprocess.run(command, **kwargs))
        except BaseException as exc:  # re-raised in the caller's thread
            error.append(exc)

    helper = threading.Thread(target=spawn, name="spawn-normal-priority")
    helper.start()
    helper.join()
    if error:
        raise error[0]
    return result[0]
