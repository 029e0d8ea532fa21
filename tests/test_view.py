"""The live view, checked by a real Foxglove WebSocket client (Foxglove's own @foxglove/ws-protocol
library in Node, tests/foxglove_client): it connects, subscribes, decodes every channel by its
schema, calls every control and the test sees the request on the bus."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from node_tools import node_tool

from bunny import keys
from bunny.bus import Bus
from bunny.messages import (
    ArmInitRequest,
    CalibrateRequest,
    ClutchRequest,
    CommandReply,
    EmergencyStop,
    EmergencyStopRequest,
    EpisodeStatus,
    ReleaseRequest,
    ServiceStats,
)
from bunny.service import ConfigError, ServiceThread, load_config
from bunny_services.recorder.config import RecorderConfig
from bunny_services.recorder.service import Recorder
from bunny_services.tools.loadgen import Stream, nominal_streams, publish_mix, stats_of
from bunny_services.tools.testing import InProcessRouter
from bunny_services.view.config import ViewConfig
from bunny_services.view.service import View

CLIENT_DIR = Path(__file__).parent / "foxglove_client"
LAYOUT = Path(__file__).parent.parent / "deploy" / "foxglove" / "layout.json"


@pytest.fixture(scope="module")
def node_client() -> list[str]:
    return node_tool(CLIENT_DIR, "client.mjs", "@foxglove/ws-protocol",
                     "the independent Foxglove client (@foxglove/ws-protocol)")


def run_client(cmd: list[str], port: int, plan: dict[str, Any], timeout_s: float = 60) -> dict[str, Any]:
    out = subprocess.run([*cmd, f"ws://127.0.0.1:{port}", json.dumps(plan)], capture_output=True, text=True,
                         timeout=timeout_s)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def scene_streams() -> list[Stream]:
    """Every stream of a running system: the load generator's, the simulation's objects, stats."""
    def stats(s: int, now: int) -> ServiceStats:
        return ServiceStats(service="robot-driver", instance="sim", stamp_ns=now, uptime_s=s, state="running",
                            gauges={"clamped/left/arm/speed": float(s // 2), "estopped": 0.0})
    streams = [*nominal_streams(),
               Stream(keys.RECORDER_STATUS, 2.0, lambda s, now: EpisodeStatus(state="recording", elapsed_s=s / 2)),
               Stream(keys.STATS(service="robot-driver", instance="sim"), 2.0, stats)]
    return [*streams, stats_of(streams)]  # the view learns the streams from the stats, as from services


@pytest.fixture()
def view(router: InProcessRouter) -> Iterator[View]:
    with ServiceThread(View, ViewConfig(bus=router.client_config(), instance="t", port=0, rate_hz=20)) as svc:
        yield svc.service


@pytest.fixture()
def traffic(router: InProcessRouter) -> Iterator[Bus]:
    bus = router.client("publisher")
    stop = threading.Event()
    thread = threading.Thread(target=publish_mix, args=(bus, scene_streams()),
                              kwargs=dict(scale=1.0, duration_s=120, stop=stop, qos=None), daemon=True)
    thread.start()
    yield bus
    stop.set()
    thread.join(5)


# ----------------------------------------------------------------------------- channels
def test_a_foxglove_client_decodes_every_channel_and_every_entity_is_on_a_frame_that_tf_gives(
        view: View, traffic: Bus, node_client: list[str]) -> None:
    derived = ["/tf", "/scene/robot", "/scene/collision_spheres", "/scene/tactile", "/scene/operator_hands",
               "/scene/objects", "/camera/front", "/camera/top"]
    json_topics = ["/" + s.key for s in scene_streams()]
    # every stream learnt from the stats and once through the view, so its channels are advertised
    assert _until(lambda: set(derived + json_topics) <= view.live.topics, 20), \
        set(derived + json_topics) - view.live.topics
    got = run_client(node_client, view.live.port, {"watch_s": 3})
    channels = {c["topic"]: c for c in got["channels"]}
    for topic in derived + json_topics:
        assert topic in channels, f"{topic} not advertised: {sorted(channels)}"
        c = channels[topic]
        assert c["count"] > 0 and c["errors"] == 0 and not c.get("schemaError"), c
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["/scene/robot"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/bunny/robot/left/state"]["encoding"] == "json"
    # the viewer's rate: at most rate_hz (20) per stream, against 100 Hz published
    assert channels["/bunny/robot/left/state"]["count"] <= 20 * 3 + 10
    tf_frames = set(channels["/tf"]["children"]) | set(channels["/tf"]["parents"])
    for topic in ("/scene/robot", "/scene/collision_spheres", "/scene/tactile", "/scene/operator_hands",
                  "/scene/objects"):
        unknown = set(channels[topic]["frames"]) - tf_frames
        assert not unknown, f"{topic}: entities on frames /tf never gives: {sorted(unknown)[:5]}"
    assert {"left/link7", "right/link7", "world"} <= tf_frames
    robot_links = set(channels["/scene/robot"]["frames"])
    assert {"left/link_base", "left/link3", "right/link7"} <= robot_links
    # the shipped layout's panels show channels the live view has (as they show the recording's)
    layout = json.loads(LAYOUT.read_text())
    for cfg in layout["configById"].values():
        wanted = set(cfg.get("topics", {})) | {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        wanted |= {cfg["topicPath"].split(".")[0]} if "topicPath" in cfg else set()
        assert wanted <= set(channels), wanted - set(channels)


def _until(check: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not check() and time.monotonic() < deadline:
        time.sleep(0.1)
    return bool(check())


def test_the_view_takes_from_the_bus_only_the_streams_a_viewer_watches(
        view: View, traffic: Bus, node_client: list[str]) -> None:
    live = view.live
    state = keys.JOINT_STATE(side="left").key
    # it learns every stream from the stats, takes each a moment to advertise its channels, lets go
    assert _until(lambda: live.streams_of("/tf") and not live.feeding, 15), live.feeding
    received = live.counters.get(f"received/{state}")
    time.sleep(1.0)
    assert live.counters.get(f"received/{state}") == received  # nobody watches: the pipeline sends it nothing
    # a viewer of /tf: the view takes the streams /tf comes from, and nothing else
    watcher = subprocess.Popen([*node_client, f"ws://127.0.0.1:{live.port}", json.dumps(
        {"watch_s": 4, "subscribe": ["/tf"]})], stdout=subprocess.PIPE, text=True)
    tf_streams = live.streams_of("/tf")
    assert state in tf_streams and keys.CAMERA(name="front").key not in tf_streams
    assert _until(lambda: live.feeding == tf_streams, 10), (live.feeding, tf_streams)
    out, _ = watcher.communicate(timeout=60)
    tf = next(c for c in json.loads(out.strip().splitlines()[-1])["channels"] if c["topic"] == "/tf")
    assert tf["count"] > 20 and tf["errors"] == 0, tf
    # it left: the view lets go
    assert _until(lambda: not live.feeding, 10), live.feeding


def test_the_layouts_buttons_call_the_views_controls_with_requests_they_accept(view: View) -> None:
    panels = json.loads(LAYOUT.read_text())["configById"]
    buttons = [cfg for pid, cfg in panels.items() if pid.startswith("CallService!")]
    controls = view.live.controls
    assert {b["serviceName"] for b in buttons} == set(controls)  # a button for every control, none for another
    for b in buttons:
        controls[b["serviceName"]].request.model_validate_json(b["requestPayload"])


def test_the_arm_turns_red_after_a_clamp_and_the_objects_stand_on_the_table(
        view: View, traffic: Bus, node_client: list[str]) -> None:
    time.sleep(2.0)  # the clamp gauge has grown once (after 1 s): the left arm is red from then on
    assert _until(lambda: {"/scene/robot", "/scene/objects"} <= view.live.topics, 20), view.live.topics
    got = run_client(node_client, view.live.port, {"watch_s": 3, "keep_last": True,
                                                   "subscribe": ["/scene/robot", "/scene/objects"]})
    channels = {c["topic"]: c for c in got["channels"]}
    # the stats say the left arm's clamp count grows every second: it stays red, the right arm not
    states = channels["/scene/robot"]["states"]
    assert states["robot/left/link3"] == ["clamped"] and states["robot/right/link3"] == ["ok"]
    objects = {e["id"]: e for e in channels["/scene/objects"]["last"]["entities"]}
    assert {"workcell/table", "object/cup", "object/toy", "object/bin"} <= set(objects)
    assert "object/left_ee" not in objects
    cup = objects["object/cup"]["cylinders"][0]
    assert (cup["pose"]["position"]["x"], cup["pose"]["position"]["y"]) == pytest.approx((0.50, 0.25))  # nominal
    assert view.live.converter.tint.state("left", time.time_ns()) == "clamped"


# ----------------------------------------------------------------------------- controls
class Served:
    """Every operator request on the bus, answered as the real service would (ok)."""

    def __init__(self, bus: Bus) -> None:
        self.requests: list[Any] = []
        self.estops: list[EmergencyStop] = []
        for rpc in (keys.ARM_INIT_RPC, keys.CLUTCH_RPC, keys.ESTOP_RPC, keys.RELEASE_RPC, keys.CALIBRATE_RPC):
            bus.serve(rpc, self._answer)
        bus.subscribe(keys.ESTOP, lambda r: self.estops.append(r.msg))

    def _answer(self, req: Any) -> CommandReply:
        self.requests.append(req)
        return CommandReply(ok=True, detail=f"did {type(req).__name__}")


def test_every_control_makes_the_clis_request_and_answers_with_the_services_reply(
        router: InProcessRouter, view: View, node_client: list[str], tmp_path: Path) -> None:
    served = Served(router.client("services"))
    calls = [
        {"service": "/episode/start", "request": {"task": "pick-place", "operator": "ada"}},
        {"service": "/arm/init", "request": {"mode": "align_center"}},
        {"service": "/clutch", "request": {"engaged": False}},
        {"service": "/haptics/recalibrate", "request": {"side": "left"}},
        {"service": "/estop", "request": {"reason": "test"}},
        {"service": "/estop/release", "request": {"reason": "test"}},
        {"service": "/episode/stop_discard", "request": {}},
        {"service": "/episode/start", "request": {"task": "pour"}},
        {"service": "/episode/stop_keep", "request": {"success": True}},
        {"service": "/clutch", "request": {"engaged": "sideways"}},  # bad: a failure that says why
        {"service": "/clutch", "request": "not json"},
    ]
    rec = RecorderConfig(bus=router.client_config(), instance="t", output_dir=str(tmp_path), foxglove=False)
    with ServiceThread(Recorder, rec):
        got = run_client(node_client, view.live.port, {"watch_s": 0.5, "calls": calls})
    names = {s["name"] for s in got["services"]}
    assert names == {"/episode/start", "/episode/stop_keep", "/episode/stop_discard", "/arm/init", "/clutch",
                     "/estop", "/estop/release", "/haptics/recalibrate"}
    answers = got["calls"]
    assert all(a["ok"] for a in answers[:9]), answers
    assert answers[0]["response"]["state"] == "recording" and answers[0]["response"]["task"] == "pick-place"
    assert answers[1]["response"] == {"ok": True, "detail": "did ArmInitRequest"}
    assert answers[8]["response"]["state"] == "idle"
    assert not answers[9]["ok"] and "engaged" in answers[9]["message"]
    assert not answers[10]["ok"] and "bad request" in answers[10]["message"]
    kinds = [type(r) for r in served.requests]
    assert kinds == [ArmInitRequest, ClutchRequest, CalibrateRequest, EmergencyStopRequest, ReleaseRequest]
    assert served.requests[1].engaged is False and served.requests[2].side == "left"
    assert [e.reason for e in served.estops] == ["test"]  # published, as bunny estop does
    kept = list(tmp_path.rglob("*.mcap"))  # the discarded one is gone
    assert [p.name for p in kept] == [Path(answers[8]["response"]["path"]).name] and answers[8]["response"]["task"] \
        == "pour"
    assert view.live.counters.get("control_rejected//clutch") == 2


def test_a_control_whose_service_is_not_running_says_so(view: View, node_client: list[str]) -> None:
    got = run_client(node_client, view.live.port, {"watch_s": 0.2, "calls": [
        {"service": "/clutch", "request": {"engaged": True}},
        {"service": "/episode/start", "request": {"task": "x"}}]})
    clutch, episode = got["calls"]
    assert clutch["ok"] and clutch["response"]["ok"] is False and "arm-control did not answer" in \
        clutch["response"]["detail"]
    assert not episode["ok"] and "recorder did not answer" in episode["message"]


# ----------------------------------------------------------------------------- exposure
def test_the_view_binds_loopback_unless_told_what_it_exposes() -> None:
    with pytest.raises(ConfigError, match="expose=true"):
        load_config(ViewConfig, overrides=["host=0.0.0.0"])
    assert load_config(ViewConfig, overrides=["host=0.0.0.0", "expose=true"]).expose
    assert load_config(ViewConfig).host == "127.0.0.1" and load_config(ViewConfig).port == 8765


# ----------------------------------------------------------------------------- hostile viewers
def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _until_listening(port: int, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"the view never listened on {port} (exit {proc.poll()})")


def test_garbage_stalled_and_greedy_viewers_cost_the_view_nothing_and_the_estop_still_works(
        router: InProcessRouter, node_client: list[str], tmp_path: Path) -> None:
    from bunny_services.tools.testing import free_tcp_port

    port = free_tcp_port()
    served = Served(router.client("robot-driver"))
    log = open(tmp_path / "view.log", "w")
    view = subprocess.Popen([sys.executable, "-m", "bunny_services.cli", "view", "--connect", router.endpoint,
                             "--port", str(port), "--set", "instance=hostile"], stdout=log, stderr=log)
    bus = router.client("publisher")
    big = bytes(np.random.default_rng(0).integers(0, 256, 128 * 1024, dtype=np.uint8))  # 128 KiB frames, 60/s
    stop = threading.Event()
    mix = [*nominal_streams(jpeg=big), *scene_streams()[-3:-1]]
    pub = threading.Thread(target=publish_mix, args=(bus, [*mix, stats_of(mix)]),
                           kwargs=dict(scale=1.0, duration_s=120, stop=stop, qos=None), daemon=True)
    pub.start()
    hostile: list[subprocess.Popen[str]] = []
    try:
        url = f"ws://127.0.0.1:{port}"
        _until_listening(port, 60, view)
        run_client(node_client, port, {"watch_s": 1.0})  # the view is up and has its channels
        rss0 = _rss_mb(view.pid)
        for plan in ({"hostile": "stall", "watch_s": 60}, {"hostile": "stall", "watch_s": 60},
                     {"hostile": "garbage", "watch_s": 2, "garbage_rounds": 50}):
            hostile.append(subprocess.Popen([*node_client, url, json.dumps(plan)], stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, text=True))
        time.sleep(4)  # the stalled viewers' queues fill with camera frames
        got = run_client(node_client, port, {"watch_s": 0.5, "calls": [
            {"service": "/estop", "request": {"reason": "flooded"}}]})
        estop = got["calls"][0]
        assert estop["ok"] and estop["response"]["ok"], estop
        assert estop["ms"] < 1000  # (on a loaded 2-core machine; typically a few ms)
        assert [e.reason for e in served.estops] == ["flooded"]
        rss = [_rss_mb(view.pid)]
        for _ in range(5):
            time.sleep(1)
            rss.append(_rss_mb(view.pid))
        assert view.poll() is None, (tmp_path / "view.log").read_text()[-2000:]
        # bounded: per stalled viewer at most its backlog (256 messages), not every frame since it stalled
        assert max(rss) - rss0 < 200, (rss0, rss)
        assert rss[-1] - rss[1] < 40, rss  # not growing
        # and a well-behaved viewer still gets every channel
        after = run_client(node_client, port, {"watch_s": 2, "subscribe": ["/tf", "/camera/front"]})
        assert all(c["count"] > 0 for c in after["channels"] if c["topic"] in ("/tf", "/camera/front"))
        # and it stops when asked, stalled viewers still connected
        t0 = time.monotonic()
        view.terminate()
        assert view.wait(10) == 0 and time.monotonic() - t0 < 5, (tmp_path / "view.log").read_text()[-2000:]
    finally:
        stop.set()
        for p in hostile:
            p.kill()
        view.terminate()
        view.wait(10)
        log.close()


def test_an_estop_is_answered_while_another_control_waits_for_a_service_that_is_not_there(
        router: InProcessRouter, view: View, node_client: list[str]) -> None:
    served = Served(router.client("robot-driver"))
    url = f"ws://127.0.0.1:{view.live.port}"
    waiting = subprocess.Popen([*node_client, url, json.dumps(
        {"watch_s": 0.2, "calls": [{"service": "/episode/start", "request": {"task": "x"}}]})],  # no recorder: 2 s
        stdout=subprocess.PIPE, text=True)
    time.sleep(0.7)  # its call is in the view, waiting
    got = run_client(node_client, view.live.port, {"watch_s": 0.1, "calls": [
        {"service": "/estop", "request": {"reason": "now"}}]})
    estop = got["calls"][0]
    assert estop["ok"] and estop["response"]["ok"] and estop["ms"] < 1000, estop
    episode = json.loads(waiting.communicate(timeout=30)[0])["calls"][0]
    assert not episode["ok"] and "did not answer" in episode["message"]
    assert [e.reason for e in served.estops] == ["now"]
