"""The secure bus (deploy/zenoh/secure-*.json5): mutual TLS and access control by identity.

A real router process (`bunny router` with the shipped secure-router.json5) on a loopback TLS
port, certificates made at run time by the shipped deploy/secure/make-test-certs.sh, and the
real robot-driver (MuJoCo) as the thing that must never apply a command from the wrong identity.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bunny import keys
from bunny.bus import Bus, BusConfig, BusError, Received, RequestError
from bunny.messages import (
    ArmInitRequest,
    ArmJointCommand,
    CalibrateRequest,
    ClutchRequest,
    CommandReply,
    EmergencyStop,
    EmergencyStopRequest,
    EpisodeRequest,
    EpisodeStatus,
    JointState,
    Message,
    ReleaseRequest,
    ResetRequest,
    SceneState,
    ServiceStats,
)
from bunny_services.tools.testing import ServiceProcess, free_tcp_port, wait_for

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
CERT_DIR_IN_CONFIGS = "/etc/bunny/tls/"
IDENTITIES = ["robot-driver", "arm-control", "hand-retarget", "recorder", "monitor", "intruder", "operator",
              "haptics-driver", "pose-bridge", "view"]

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl for test certificates")


def make_certs(out: Path, *names: str) -> None:
    subprocess.run(["bash", str(DEPLOY / "secure" / "make-test-certs.sh"), str(out), *names],
                   check=True, capture_output=True, timeout=60)


def render(template: str, cert_dir: Path, identity: str | None, out: Path) -> Path:
    """The shipped config with its certificate paths pointing at ``cert_dir`` (as a mount would)."""
    text = (DEPLOY / "zenoh" / template).read_text()
    if identity is not None:
        text = text.replace(f"{CERT_DIR_IN_CONFIGS}client.", f"{cert_dir}/{identity}.")
    text = text.replace(CERT_DIR_IN_CONFIGS, f"{cert_dir}/")
    out.write_text(text)
    return out


class SecureBus:
    """The secure router on a free loopback port, and client configs per identity."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.certs = root / "tls"
        self.port = free_tcp_port()
        # The name in the router certificate is verified: connect by "localhost".
        self.endpoint = f"tls/localhost:{self.port}"

    def client_config(self, identity: str | None) -> Path:
        name = identity or "no-certificate"
        return render("secure-client.json5", self.certs, identity, self.root / f"client-{name}.json5")

    def open(self, identity: str | None, *, timeout_s: float = 3.0) -> Bus:
        path = self.client_config(identity)
        return Bus.open(BusConfig(zenoh_config=str(path), connect=[self.endpoint], open_timeout_s=timeout_s),
                        name=f"test-{identity}")

    def service_args(self, identity: str) -> list[str]:
        return ["--connect", self.endpoint, "--set", f"bus.zenoh_config={self.client_config(identity)}",
                "--set", f"instance=test-{identity}"]


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureBus]:
    bus = SecureBus(tmp_path_factory.mktemp("secure"))
    make_certs(bus.certs, *IDENTITIES)
    config = render("secure-router.json5", bus.certs, None, bus.root / "router.json5")
    args = ["router", "--listen", f"tls/127.0.0.1:{bus.port}", "--set", f"bus.zenoh_config={config}"]
    with ServiceProcess(args) as router:
        _wait_until_joinable(bus, router)
        yield bus


def _wait_until_joinable(bus: SecureBus, router: ServiceProcess) -> None:
    deadline = time.monotonic() + 15.0
    while True:
        assert router.proc.poll() is None, f"router exited: {router.stderr_tail()}"
        try:
            bus.open("monitor", timeout_s=1.0).close()
            return
        except BusError:
            if time.monotonic() > deadline:
                raise


def collect(bus: Bus, topic: keys.Topic[Message], into: list | None = None) -> list[Received]:
    got: list[Received] = [] if into is None else into
    bus.subscribe(topic, got.append)
    return got


def reply_as(rpc: keys.Rpc[Message, Message], detail: str) -> Message:
    """A valid reply of ``rpc``'s type that names who sent it."""
    if rpc.reply is EpisodeStatus:
        return EpisodeStatus(state="idle", detail=detail)
    return CommandReply(ok=True, detail=detail)


def publish_states(bus: Bus, n: int) -> None:
    """``n`` left-arm joint states from ``bus``'s identity."""
    pub = bus.publisher(keys.JOINT_STATE(side="left"))
    z7, z10 = np.zeros(7), np.zeros(10)
    for seq in range(n):
        pub.put(JointState(side="left", stamp_ns=time.time_ns(), seq=seq, arm_q_rad=z7, arm_dq_rad_s=z7,
                           arm_effort_nm=z7, hand_q_rad=z10, hand_dq_rad_s=z10, hand_effort=z10))


# --------------------------------------------------------------------------- who may join
def test_a_member_identity_joins_and_exchanges_data(secure: SecureBus) -> None:
    with secure.open("monitor") as observer, secure.open("robot-driver") as robot:
        states = collect(observer, keys.JOINT_STATE(side="left"))
        time.sleep(0.3)
        publish_states(robot, 5)
        wait_for(lambda: len(states) == 5, 3.0)


def test_a_session_without_a_client_certificate_cannot_connect(secure: SecureBus) -> None:
    path = secure.root / "no-cert.json5"
    text = secure.client_config(None).read_text()
    # The shipped client config minus its identity: a TLS client that trusts the CA, no certificate.
    lines = [ln for ln in text.splitlines() if "connect_private_key" not in ln
             and "connect_certificate" not in ln and "enable_mtls" not in ln]
    path.write_text("\n".join(lines))
    with pytest.raises(BusError):
        Bus.open(BusConfig(zenoh_config=str(path), connect=[secure.endpoint], open_timeout_s=2.0), "anon")


def test_a_certificate_from_another_authority_cannot_connect(secure: SecureBus, tmp_path: Path) -> None:
    forged = tmp_path / "forged"
    make_certs(forged, "arm-control")  # same CN, a CA the router does not trust
    config = render("secure-client.json5", forged, "arm-control", tmp_path / "forged.json5")
    # ... and trusting the real CA, so only the client certificate is wrong.
    config.write_text(config.read_text().replace(f"{forged}/ca.pem", f"{secure.certs}/ca.pem"))
    with pytest.raises(BusError):
        Bus.open(BusConfig(zenoh_config=str(config), connect=[secure.endpoint], open_timeout_s=2.0), "forged")


def test_plain_tcp_to_the_secure_router_cannot_connect(secure: SecureBus) -> None:
    with pytest.raises(BusError):
        Bus.open(BusConfig(connect=[f"tcp/127.0.0.1:{secure.port}"], open_timeout_s=2.0), "plain")


def test_a_valid_certificate_that_no_policy_names_sees_nothing(secure: SecureBus) -> None:
    """CN=intruder holds a certificate from the bus's own CA: it connects, and nothing flows."""
    with secure.open("robot-driver") as robot, secure.open("intruder") as intruder, \
            secure.open("monitor") as observer:
        seen_by_intruder = collect(intruder, keys.JOINT_STATE(side="left"))
        seen_by_monitor = collect(observer, keys.JOINT_STATE(side="left"))
        time.sleep(0.3)
        publish_states(robot, 10)
        wait_for(lambda: len(seen_by_monitor) == 10, 3.0)
        time.sleep(0.2)
        assert seen_by_intruder == []


# --------------------------------------------------------------------------- who may command
def test_only_the_arm_control_identity_gets_an_arm_command_applied(secure: SecureBus) -> None:
    args = ["robot-driver", *secure.service_args("robot-driver"), "--set", "sim.viewer=off",
            "--set", "sides=[left]", "--set", "stats_period_s=0.25"]
    with secure.open("monitor") as observer, ServiceProcess(args) as driver:
        applied = collect(observer, keys.APPLIED_ARM(side="left"))
        stats = collect(observer, keys.STATS(service="robot-driver", instance="test-robot-driver"))
        wait_for(lambda: len(applied) >= 20 or driver.proc.poll() is not None, 30.0)
        assert driver.proc.poll() is None, driver.stderr_tail()
        q_home = applied[-1].msg.q_rad.copy()
        target = q_home + np.array([0.3, 0, 0, 0, 0, 0, 0])

        def command_for(seconds: float, bus: Bus) -> None:
            pub = bus.publisher(keys.ARM_COMMAND(side="left"))
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                pub.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), q_rad=target))
                time.sleep(0.01)

        # Members that may not command (the recorder), and a stranger (intruder): not applied.
        for identity in ("recorder", "intruder"):
            with secure.open(identity) as impostor:
                time.sleep(0.3)
                mark = len(applied)
                command_for(1.0, impostor)
                moved = max(float(np.max(np.abs(r.msg.q_rad - q_home))) for r in applied[mark:])
                assert len(applied) - mark >= 20 and moved < 1e-6, identity
        wait_for(lambda: len(stats) >= 2, 3.0)
        received = stats[-1].msg.counters.get(f"received/{keys.ARM_COMMAND(side='left')}", 0)
        assert received == 0, "a denied command reached robot-driver's process"

        # arm-control's identity: the same command is applied (ramping at the speed cap).
        with secure.open("arm-control") as arm_control:
            time.sleep(0.3)
            mark = len(applied)
            command_for(1.0, arm_control)
            moved = max(float(r.msg.q_rad[0] - q_home[0]) for r in applied[mark:])
            assert moved > 0.05
        code, _ = driver.terminate()
        assert code == 0


# --------------------------------------------------------------------------- who may ask and serve
#: deploy/secure/README.md's request table: key, a request, its server, one identity allowed to
#: ask, one denied (a member where only the operator may ask; a stranger where every member may).
RPC_TABLE = [
    (keys.ESTOP_RPC, EmergencyStopRequest(reason="t"), "robot-driver", "monitor", "intruder"),
    (keys.RELEASE_RPC, ReleaseRequest(reason="t"), "robot-driver", "operator", "monitor"),
    (keys.RESET_RPC, ResetRequest(seed=1), "robot-driver", "operator", "recorder"),
    (keys.ARM_INIT_RPC, ArmInitRequest(mode="align_center"), "arm-control", "operator", "hand-retarget"),
    (keys.CLUTCH_RPC, ClutchRequest(engaged=True), "arm-control", "operator", "pose-bridge"),
    (keys.CLUTCH_RPC, ClutchRequest(engaged=False), "arm-control", "view", "hand-retarget"),  # the view's controls
    (keys.CALIBRATE_RPC, CalibrateRequest(), "haptics-driver", "operator", "robot-driver"),
    (keys.EPISODE_RPC, EpisodeRequest(action="mark"), "recorder", "operator", "arm-control"),
]


@pytest.mark.parametrize(("rpc", "request_msg", "owner", "allowed", "denied"), RPC_TABLE,
                         ids=[f"{row[0].key.split('/@rpc/')[1]}-by-{row[3]}" for row in RPC_TABLE])
def test_a_request_is_served_by_its_owner_alone_and_asked_only_by_whom_the_table_allows(
        secure: SecureBus, rpc: keys.Rpc[Message, Message], request_msg: Message, owner: str, allowed: str,
        denied: str) -> None:
    impostor_id = next(i for i in ("recorder", "pose-bridge") if i not in (owner, allowed, denied))
    served: list[Message] = []
    stolen: list[Message] = []
    with secure.open(owner) as server, secure.open(impostor_id) as impostor, secure.open(allowed) as caller, \
            secure.open(denied) as stranger:
        server.serve(rpc, lambda r: (served.append(r), reply_as(rpc, owner))[1])
        # another member declares the same queryable: its declaration is refused, it never hears a request
        impostor.serve(rpc, lambda r: (stolen.append(r), reply_as(rpc, "x"))[1])
        time.sleep(0.3)
        reply = caller.request(rpc, request_msg, timeout_s=3.0)  # exactly one server answered
        assert reply.detail == owner and len(served) == 1 and stolen == []
        with pytest.raises(RequestError):
            stranger.request(rpc, request_msg, timeout_s=1.0)
        assert len(served) == 1, f"{denied} reached {rpc}"


def test_no_identity_can_speak_for_another_service(secure: SecureBus) -> None:
    """Liveliness tokens and stats name a service: only that service's identity may declare them."""
    with secure.open("monitor") as observer, secure.open("recorder") as liar, secure.open("robot-driver") as robot:
        alive: list[str] = []
        observer.watch_alive(keys.ALL_ALIVE, lambda k, up: alive.append(k) if up else None)
        stats = collect(observer, keys.ALL_STATS)
        time.sleep(0.3)
        liar.declare_alive(keys.alive("robot-driver", "fake"))
        robot.declare_alive(keys.alive("robot-driver", "real"))
        for bus, instance in ((liar, "fake"), (robot, "real")):
            bus.publisher(keys.STATS(service="robot-driver", instance=instance)).put(ServiceStats(
                service="robot-driver", instance=instance, stamp_ns=time.time_ns(), uptime_s=1.0, state="running"))
        wait_for(lambda: keys.alive("robot-driver", "real") in alive and len(stats) >= 1, 3.0)
        time.sleep(0.3)
        assert keys.alive("robot-driver", "fake") not in alive
        assert [r.msg.instance for r in stats if r.msg.service == "robot-driver"] == ["real"]


def test_the_scene_comes_from_robot_driver_alone_and_any_member_may_publish_a_stop(secure: SecureBus) -> None:
    with secure.open("monitor") as observer, secure.open("robot-driver") as robot, \
            secure.open("recorder") as member, secure.open("intruder") as stranger:
        scenes = collect(observer, keys.SIM_SCENE)
        stops = collect(observer, keys.ESTOP)
        time.sleep(0.3)
        for bus in (robot, member):
            bus.publisher(keys.SIM_SCENE).put(SceneState(stamp_ns=time.time_ns(), seq=0, sim_time_s=0.0,
                                                                     bodies=[]))
        for bus in (member, stranger):
            bus.publisher(keys.ESTOP).put(EmergencyStop(stamp_ns=time.time_ns(),
                                                                                   reason=bus.name))
        wait_for(lambda: len(scenes) >= 1 and len(stops) >= 1, 3.0)
        time.sleep(0.3)
        assert len(scenes) == 1  # robot-driver's (it was silently dropped in secure mode before)
        assert [r.msg.reason for r in stops] == ["test-recorder"]
