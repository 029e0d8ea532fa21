"""The one list of bunny's services: what each one is, which module runs it, and how ``bunny up``
starts it. Every tool that starts or names services reads it (``bunny``, ``bunny up``,
``bunny demo``, ``bunny eval``, the deployment tests); no service reads it, and it imports none.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ServiceInfo:
    name: str
    #: The module whose ``cli(argv) -> int`` runs the service as a program.
    module: str
    summary: str
    #: A part of the teleoperation pipeline: ``bunny up`` starts it (the monitor is not).
    pipeline: bool = True
    #: Its SCHED_RR priority under ``--realtime`` and in the deployments; None: it stays normal.
    realtime_priority: int | None = None
    #: It runs any robot file's robot (its class's ``runs_any_robot``); else the default robot only,
    #: and ``bunny up --robot`` / ``bunny demo --robot`` leave it out for another.
    any_robot: bool = True


#: In start order: the router first, the robot before anything that commands it.
SERVICES: tuple[ServiceInfo, ...] = (
    ServiceInfo("router", "bunny_services.router.service",
                "Zenoh router for the bunny bus (the zenoh wheel ships no zenohd)"),
    ServiceInfo("robot-driver", "bunny_services.robot_driver.service",
                "applies commands to the arms and hands (MuJoCo or hardware)", realtime_priority=30),
    ServiceInfo("arm-control", "bunny_services.arm_control.service",
                "wrist poses -> arm joint commands (IK, collision, singularity)", realtime_priority=20),
    ServiceInfo("hand-retarget", "bunny_services.hand_retarget.service",
                "finger keypoints -> robot hand joint commands", realtime_priority=20),
    ServiceInfo("pose-bridge", "bunny_services.pose_bridge.service",
                "Vision Pro hand tracking (gRPC) -> hand frames on the bus", realtime_priority=20),
    ServiceInfo("haptics-driver", "bunny_services.haptics_driver.service",
                "touch readings -> vibration PWM over serial to the glove", realtime_priority=15),
    ServiceInfo("recorder", "bunny_services.recorder.service", "every stream -> MCAP episodes that open in Foxglove"),
    ServiceInfo("policy-runner", "bunny_services.policy_runner.service",
                "a learned policy -> joint targets that arm-control and hand-retarget check and apply", pipeline=False),
    ServiceInfo("view", "bunny_services.view.service",
                "the running system live in Foxglove (WebSocket), with the operator's controls", pipeline=False),
    ServiceInfo("monitor", "bunny_services.monitor.service",
                "which services are alive, their state, counters and loop timing", pipeline=False),
)

BY_NAME: dict[str, ServiceInfo] = {s.name: s for s in SERVICES}
#: The pipeline's services, in start order.
PIPELINE: tuple[str, ...] = tuple(s.name for s in SERVICES if s.pipeline)
#: What ``bunny up`` starts by default and the deployments (compose, systemd) run: the pipeline and
#: its live view (``bunny up --no-view`` leaves the view out).
DEPLOYED: tuple[str, ...] = (*PIPELINE, "view")
#: The control path's real-time priorities (``bunny up --realtime``, systemd units, compose). The
#: robot-driver, the safety layer, preempts everything; then the motion path; then the touch
#: feedback. The recorder stays normal: it buffers. So does the router: routed, real-time, it
#: cut the hops' latency most, but relayed each message the moment it came instead of batching
#: what arrived together, took twice the CPU (19 % against 8-9 % of a core) and starved the rest
#: of a 2-core machine (the recorder missed its deadline); direct, the control path does not pass it.
REALTIME: dict[str, int] = {s.name: s.realtime_priority for s in SERVICES if s.realtime_priority is not None}
#: The control path: one process by default under ``bunny up`` and ``bunny demo`` on one host
#: (``bunny group``; ``--colocate none`` runs each alone). Measured on the 2-core VM: the arm
#: path's p50 -20 %, the control path's CPU -9 % (``benchmarks/README.md``).
CONTROL_PATH: tuple[str, ...] = ("pose-bridge", "hand-retarget", "arm-control")
