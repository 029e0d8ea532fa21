"""The recorder: JSON form, episode files that open in Foxglove, loss accounting, episodes, export, report."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from bunny import jsonform, keys
from bunny.codec import encode
from bunny.messages import (
    ArmJointCommand,
    CameraFrame,
    EpisodeRequest,
    EpisodeStatus,
    HandJointCommand,
    HandTrackingFrame,
    JointState,
    Message,
    ServiceStats,
    TactileFrame,
)
from bunny.service import ServiceThread
from bunny_services.recorder.config import RecorderConfig
from bunny_services.recorder.episodes import EpisodeManager
from bunny_services.recorder.service import Recorder
from bunny_services.recorder.writer import EpisodeWriter, Item, WriterSettings
from bunny_services.tools.episodes.cli import export_cli, record_cli, recover_cli, report_cli
from bunny_services.tools.episodes.episode_file import read_episode
from bunny_services.tools.episodes.export import FORCE_THRESHOLD, IMPULSE_THRESHOLD, ExportError, export_zarr
from bunny_services.tools.episodes.report import report
from bunny_services.tools.loadgen import nominal_streams, publish_mix, sequence_of
from bunny_services.tools.testing import InProcessRouter
from bunny_services.tools.testing import wait_for as _wait_for

FOXGLOVE_SCHEMAS = {"foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.CompressedImage"}


def wait_for(predicate, timeout_s: float = 10.0, what: str = "condition") -> float:  # type: ignore[no-untyped-def]
    """The shared wait with this file's 10 s default (writer threads on a loaded machine)."""
    return _wait_for(predicate, timeout_s, what)


def sample_messages() -> list[tuple[str, Message]]:
    """One message of every stream of the system mix, plus status and stats."""
    now = time.time_ns()
    out = [(s.key, s.make(7, now)) for s in nominal_streams(cameras=True)]
    out.append((keys.RECORDER_STATUS, EpisodeStatus(state="recording", episode_id="e", success=True)))
    out.append(("bunny/x/stats", ServiceStats(service="a", instance="b", stamp_ns=now, uptime_s=1.0,
                                              state="running", counters={"c": 1}, gauges={"g": 0.5})))
    return out


# ----------------------------------------------------------------------------- JSON form
@pytest.mark.parametrize("key, msg", sample_messages(), ids=lambda v: v if isinstance(v, str) else "")
def test_the_json_form_is_lossless_and_valid_against_its_derived_schema(key: str, msg: Message) -> None:
    data = jsonform.to_json(msg)
    obj = json.loads(data)
    jsonschema.Draft202012Validator(jsonform.json_form_schema(type(msg))).validate(obj)
    assert encode(jsonform.from_json(type(msg), data)) == encode(msg)  # byte-identical replay


@pytest.mark.parametrize("key, msg", sample_messages(), ids=lambda v: v if isinstance(v, str) else "")
def test_the_fast_json_encoder_writes_what_the_plain_json_form_is(key: str, msg: Message) -> None:
    assert json.loads(jsonform.to_json(msg)) == json.loads(json.dumps(jsonform.to_obj(msg), allow_nan=False))


def test_json_form_writes_arrays_as_plottable_lists_and_its_schema_says_so() -> None:
    msg = TactileFrame(side="left", stamp_ns=1, seq=0, fsr_counts=np.arange(30, dtype=np.uint16))
    assert json.loads(jsonform.to_json(msg))["fsr_counts"][:3] == [0, 1, 2]
    schema = jsonform.json_form_schema(TactileFrame)
    fsr = schema["properties"]["fsr_counts"]
    assert fsr["type"] == "array" and "minItems" not in fsr  # a hand has any number of sensors
    assert fsr["items"] == {"type": "integer", "minimum": 0, "maximum": 65535}
    assert "$ref" not in json.dumps(jsonform.json_form_schema(HandTrackingFrame))
    arm = ArmJointCommand(side="left", stamp_ns=1, q_rad=np.zeros(7))
    arm_schema = jsonform.json_form_schema(ArmJointCommand)
    q = arm_schema["properties"]["q_rad"]
    assert (q["minItems"], q["maxItems"]) == (6, 7)  # an arm of 6 or 7 joints
    with pytest.raises(jsonschema.ValidationError):  # a wrong shape does not validate
        jsonschema.validate({**json.loads(jsonform.to_json(arm)), "q_rad": [1.0, 2.0]}, arm_schema)


# ----------------------------------------------------------------------------- writer
def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / "e.mcap", WriterSettings(queue_max_messages=16, min_free_disk_bytes=0, foxglove=False))
    w.start({"episode": {"task": "t"}})
    msgs = [(keys.TACTILE(side="left").key,
             TactileFrame(side="left", stamp_ns=i, seq=i, fsr_counts=np.zeros(30, np.uint16)))
            for i in range(3000)]
    accepted = sum(w.submit(Item(k, m, None, 1000 + i)) for i, (k, m) in enumerate(msgs))
    w.finish()
    acc = w.accounting()[keys.TACTILE(side="left").key]
    assert w.dropped > 0 and accepted + w.dropped == 3000
    assert acc["written"] == accepted == w.messages and acc["dropped"] == w.dropped
    summary = make_reader(open(tmp_path / "e.mcap", "rb")).get_summary()
    assert summary is not None and summary.statistics.message_count == accepted


def _blocked_writer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, settings: WriterSettings,
                    delay_s: float = 0.0) -> tuple[EpisodeWriter, threading.Event]:
    """A writer whose thread waits for ``go`` before it writes anything (a backlog builds), then
    takes ``delay_s`` per message (a slow disk)."""
    go = threading.Event()
    real_write = EpisodeWriter._write

    def slow_write(self: EpisodeWriter, item: Item) -> None:
        go.wait()
        time.sleep(delay_s)
        real_write(self, item)

    monkeypatch.setattr(EpisodeWriter, "_write", slow_write)
    w = EpisodeWriter(tmp_path / "e.mcap", settings)
    w.start({})
    return w, go


def _frame(i: int, n_bytes: int) -> CameraFrame:
    return CameraFrame(camera="front", stamp_ns=i, seq=i, encoding="jpeg", width_px=8, height_px=8, data=bytes(n_bytes))


def test_the_queue_is_bounded_in_bytes_as_well(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """50,000 camera frames of 16 MiB would have fitted in the count-bounded queue."""
    mib = 2**20
    w, go = _blocked_writer(tmp_path, monkeypatch, WriterSettings(queue_max_bytes=3 * mib + 10, min_free_disk_bytes=0,
                                                                   foxglove=False))
    accepted = [w.submit(Item(keys.CAMERA(name="front").key, _frame(i, 16), None, i, size_bytes=mib)) for i in range(6)]
    assert accepted[:3] == [True, True, True] and not any(accepted[4:])  # the first may already be taken
    go.set()
    w.finish()
    assert w.messages == sum(accepted) and w.dropped == 6 - sum(accepted) and w.messages_on_disk == w.messages


def test_a_stop_under_a_backlog_drains_for_drain_s_then_counts_the_rest_and_closes_the_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    w, go = _blocked_writer(tmp_path, monkeypatch, WriterSettings(drain_s=0.5, min_free_disk_bytes=0, foxglove=False),
                            delay_s=0.01)
    for i in range(300):
        assert w.submit(Item(keys.CAMERA(name="front").key, _frame(i, 1000), None, i, size_bytes=1000))
    go.set()
    t0 = time.monotonic()
    w.finish()  # 300 x 10 ms of writing would take 3 s
    assert time.monotonic() - t0 < 1.5
    assert 10 < w.messages < 300 and w.messages + w.dropped == 300 and "stopped draining" in (w.failure or "")
    summary = make_reader(open(tmp_path / "e.mcap", "rb")).get_summary()  # a finished, indexed file
    assert summary is not None and summary.statistics.message_count == w.messages


def test_sequence_gaps_upstream_are_counted(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / "e.mcap", WriterSettings(min_free_disk_bytes=0, foxglove=False))
    w.start({})
    for seq in (0, 1, 2, 5, 6, 3):
        w.submit(Item(keys.TACTILE(side="right").key, TactileFrame(side="right", stamp_ns=seq, seq=seq,
                                                          fsr_counts=np.zeros(30, np.uint16)), None, seq))
    w.finish()
    acc = w.accounting()[keys.TACTILE(side="right").key]
    assert acc["seq_gaps"] == 2 and acc["seq_backwards"] == 1 and acc["written"] == 6


def test_disk_space_is_checked_before_and_during_recording(tmp_path: Path) -> None:
    free = {"bytes": 10 * 2**20}
    settings = WriterSettings(min_free_disk_bytes=100 * 2**20, disk_check_period_s=0.05, foxglove=False)
    with pytest.raises(OSError, match="free"):
        EpisodeWriter(tmp_path / "a.mcap", settings, free_bytes=lambda _: free["bytes"]).start({})
    free["bytes"] = 200 * 2**20
    manager = EpisodeManager(tmp_path, settings,
                             writer_factory=lambda p, s: EpisodeWriter(p, s, free_bytes=lambda _: free["bytes"]))
    assert manager.handle(EpisodeRequest(action="start", task="t")).state == "recording"
    free["bytes"] = 1 * 2**20  # the disk fills up
    wait_for(lambda: manager.episode is not None and manager.episode.writer.finished.is_set(), what="writer stop")
    ended = manager.poll()
    assert ended is not None and "disk space low" in ended.detail and manager.episode is None
    meta = {m.name: m.metadata for m in make_reader(open(ended.path, "rb")).iter_metadata()}
    assert "disk space low" in meta["episode_result"]["writer_failure"]  # the file is finished, and says why


# ----------------------------------------------------------------------------- episodes on the bus
@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[tuple[InProcessRouter, ServiceThread, Path]]:
    with InProcessRouter() as router:
        cfg = RecorderConfig(bus=router.client_config(), instance="t", output_dir=str(tmp_path / "rec"),
                             min_free_disk_mb=1, status_period_s=0.1, init_mode="align_center")
        with ServiceThread(Recorder, cfg) as svc:
            yield router, svc, tmp_path / "rec"


def test_the_recorder_keeps_the_stats_of_at_most_max_services_names(tmp_path: Path) -> None:
    """Any session can announce any service name: the tables for the episode metadata stop growing."""
    with InProcessRouter() as router:
        cfg = RecorderConfig(bus=router.client_config(), instance="t", output_dir=str(tmp_path), min_free_disk_mb=1,
                             max_services=4)
        with ServiceThread(Recorder, cfg) as svc:
            liar = router.client("liar")
            for i in range(10):
                liar.publisher(keys.STATS(service=f"made-up-{i}", instance="lab")).put(ServiceStats(
                    service=f"made-up-{i}", instance="lab", stamp_ns=time.time_ns(), uptime_s=1.0, state="running"))
            _wait_for(lambda: svc.service.counters.get("dropped/service_names") >= 6, 5)
            assert len(svc.service._stats) <= 4


def request(bus, action: str, **kw) -> EpisodeStatus:  # type: ignore[no-untyped-def]
    return bus.request(keys.EPISODE_RPC, EpisodeRequest(action=action, **kw), timeout_s=10)


def test_episode_requests_start_mark_stop_and_discard(recorder) -> None:  # type: ignore[no-untyped-def]
    router, svc, out = recorder
    bus = router.client("operator")
    assert "not recording" in request(bus, "stop").detail
    st = request(bus, "start", task="Grasp toy", operator="ana")
    assert st.state == "recording" and st.path.endswith("_grasp-toy.mcap")
    assert "already recording" in request(bus, "start", task="other").detail
    assert request(bus, "mark", success=False, notes="dropped it").success is False
    pub = bus.publisher(keys.TACTILE(side="left"))
    wait_for(lambda: pub.has_subscribers, what="recorder subscription")
    for i in range(20):
        pub.put(TactileFrame(side="left", stamp_ns=time.time_ns(), seq=i, fsr_counts=np.full(30, i, np.uint16)))
    wait_for(lambda: svc.service.episodes.episode.writer.messages >= 20, what="20 messages")
    saved = request(bus, "stop", success=True)
    assert saved.state == "idle" and saved.detail == "saved (request)" and saved.success is True
    with open(saved.path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        counts = {c.topic: reader.get_summary().statistics.channel_message_counts[i]
                  for i, c in reader.get_summary().channels.items()}
    assert meta["episode"]["task"] == "Grasp toy" and meta["episode"]["operator"] == "ana"
    assert meta["episode"]["init_mode"] == "align_center"
    assert json.loads(meta["recorder_config"]["json"])["output_dir"] == str(out)
    assert "recorder/t" in meta["services"]  # who was alive, with their last stats
    assert meta["episode_result"]["success"] == "true" and "dropped it" in meta["episode_result"]["notes"]
    assert counts["/bunny/robot/left/tactile"] == 20
    doomed = request(bus, "start", task="Grasp toy")
    assert request(bus, "discard").detail == "discarded" and not Path(doomed.path).exists()
    assert Path(saved.path).exists() and len(list(out.glob("*.mcap"))) == 1


def test_the_status_is_published_periodically_while_recording(recorder) -> None:  # type: ignore[no-untyped-def]
    router, _, _ = recorder
    bus = router.client("watch")
    got: list[EpisodeStatus] = []
    bus.subscribe(keys.RECORDER_STATUS, lambda r: got.append(r.msg))
    request(bus, "start", task="t")
    wait_for(lambda: any(s.state == "recording" and s.elapsed_s > 0.15 for s in got), what="recording status")
    request(bus, "stop")


# ----------------------------------------------------------------------------- load: every message accounted for
@pytest.fixture(scope="module")
def load_episode(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """3 s of the full system mix (cameras included) at 2x nominal rate, recorded."""
    out = tmp_path_factory.mktemp("load")
    with InProcessRouter() as router:
        cfg = RecorderConfig(bus=router.client_config(), instance="load", output_dir=str(out), min_free_disk_mb=1)
        with ServiceThread(Recorder, cfg) as svc:
            bus = router.client("load")
            st = request(bus, "start", task="load")
            streams = nominal_streams(cameras=True)
            sent = publish_mix(bus, streams, scale=2.0, duration_s=3.0)
            writer = svc.service.episodes.episode.writer
            wait_for(lambda: sum(writer.accounting().get(k, {}).get("written", 0) for k in sent) >= sum(sent.values()),
                     timeout_s=20, what="every message written")
            request(bus, "stop")
    return {"path": Path(st.path), "sent": sent, "streams": {s.key: s.cls for s in streams}}


def test_load_at_twice_the_nominal_rate_loses_nothing(load_episode: dict) -> None:
    ep = read_episode(load_episode["path"])
    for key, n in load_episode["sent"].items():
        cls = load_episode["streams"][key]
        seqs = sorted(sequence_of(jsonform.from_obj(cls, m)) for m in ep.streams[key].messages)
        assert seqs == list(range(n)), f"{key}: {n - len(set(seqs))} lost"
    assert sum(load_episode["sent"].values()) > 8000
    assert json.loads(ep.result["dropped"]) == 0


def test_every_channel_has_a_schema_foxglove_supports_and_messages_validate(load_episode: dict) -> None:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    with open(load_episode["path"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        pools: dict[int, type] = {}
        validators: dict[int, jsonschema.Draft202012Validator] = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas[ch.schema_id]
            if ch.message_encoding == "json":
                assert schema.encoding == "jsonschema" and schema.name.startswith("bunny.")
                validators[cid] = jsonschema.Draft202012Validator(json.loads(schema.data))
            else:
                assert (ch.message_encoding, schema.encoding) == ("protobuf", "protobuf")
                assert schema.name in FOXGLOVE_SCHEMAS
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for fd in fds.file:
                    pool.Add(fd)
                pools[cid] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        topics = {c.topic for c in summary.channels.values()}
        assert {"/tf", "/scene/operator_hands", "/scene/collision_spheres", "/scene/tactile",
                "/camera/front", "/camera/top"} <= topics
        checked: dict[int, int] = {}
        for _, ch, msg in reader.iter_messages():
            if checked.get(ch.id, 0) >= 25:  # the first 25 of every channel: enough, and fast
                continue
            checked[ch.id] = checked.get(ch.id, 0) + 1
            if ch.id in validators:
                validators[ch.id].validate(json.loads(msg.data))
            else:
                decoded = pools[ch.id].FromString(msg.data)
                if ch.topic == "/tf":
                    assert len(decoded.transforms) == 8 + 11 + 30  # arm links, hand links, FSR sites of one side
                    assert {t.parent_frame_id for t in decoded.transforms} == {"world"}
                    base = decoded.transforms[0]
                    side = base.child_frame_id.split("/")[0]
                    assert base.child_frame_id.endswith("/link_base")
                    assert base.translation.y == pytest.approx(0.4 if side == "left" else -0.4)
        assert set(checked) == set(summary.channels)


# ----------------------------------------------------------------------------- export alignment
T0_NS = 1_700_000_000_000_000_000
STEP_NS = 10_000_000  # joint states and tactile at 100 Hz


def q0_of(t_s: float) -> float:
    """The known time course of left joint1: a slow sine."""
    return 0.5 * np.sin(2 * np.pi * 0.5 * t_s)


def png(value: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), value, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def synthesised_written(writer) -> int:  # type: ignore[no-untyped-def]
    """Messages of the synthesised streams written so far (not the recorder's own status, which
    is recorded too: counting it, the wait could end while the last camera frames were in flight)."""
    return sum(st.written for key, st in writer.keys.items() if key != keys.RECORDER_STATUS.key)


def synthesise_episode(bus, duration_s: float = 3.0) -> int:  # type: ignore[no-untyped-def]
    """Publish a sim episode with known signals through the bus (stamps synthetic, exact).

    left joint1 = q0_of(t); right side stamps offset by 3 ms (so left values are interpolated);
    left FSR 0 = a ramp of 2000 counts/s from t = 1 s; camera 'front' at 30 Hz, frame i has
    brightness i; arm and hand commands = state + 0.1 rad.
    """
    pubs = {t: bus.publisher(t) for t in (
        keys.JOINT_STATE(side="left"), keys.JOINT_STATE(side="right"), keys.TACTILE(side="left"),
        keys.APPLIED_ARM(side="left"), keys.APPLIED_ARM(side="right"), keys.CAMERA(name="front"),
        keys.APPLIED_HAND(side="left"), keys.APPLIED_HAND(side="right"))}
    wait_for(lambda: all(p.has_subscribers for p in pubs.values()), what="recorder subscriptions")
    n, sent = int(duration_s * 100) + 1, 0
    for i in range(n):
        for side, offset_ns in (("left", 0), ("right", 3_000_000)):
            t_ns = T0_NS + i * STEP_NS + offset_ns
            t_s = (t_ns - T0_NS) * 1e-9
            q = np.zeros(7)
            q[0] = q0_of(t_s)
            pubs[keys.JOINT_STATE(side=side)].put(JointState(
                side=side, stamp_ns=t_ns, seq=i, arm_q_rad=q, arm_dq_rad_s=np.zeros(7), arm_effort_nm=np.zeros(7),
                hand_q_rad=np.full(10, 0.2), hand_dq_rad_s=np.zeros(10), hand_effort=np.zeros(10)))
            pubs[keys.APPLIED_ARM(side=side)].put(ArmJointCommand(side=side, stamp_ns=t_ns, q_rad=q + 0.1))
            pubs[keys.APPLIED_HAND(side=side)].put(HandJointCommand(
                side=side, stamp_ns=t_ns, q_active_rad=np.full(6, 0.3), q_full_rad=np.full(10, 0.3)))
            sent += 3
        force = np.zeros(30, np.uint16)
        force[0] = max(0.0, (i * STEP_NS * 1e-9 - 1.0) * 2000)
        pubs[keys.TACTILE(side="left")].put(TactileFrame(side="left", stamp_ns=T0_NS + i * STEP_NS, seq=i,
                                                         fsr_counts=force))
        sent += 1
    for j in range(int(duration_s * 30) + 1):
        pubs[keys.CAMERA(name="front")].put(CameraFrame(camera="front", stamp_ns=T0_NS + j * 33_333_333, seq=j,
                                                   encoding="png", width_px=8, height_px=8, data=png(j)))
        sent += 1
    return sent


@pytest.fixture
def sim_episode(recorder) -> Path:  # type: ignore[no-untyped-def]
    router, svc, _ = recorder
    bus = router.client("sim")
    st = request(bus, "start", task="sim")
    sent = synthesise_episode(bus)
    writer = svc.service.episodes.episode.writer
    wait_for(lambda: synthesised_written(writer) >= sent, timeout_s=20, what="every message written")
    request(bus, "stop", success=True)
    return Path(st.path)


def test_export_aligns_streams_on_the_10_hz_grid(sim_episode: Path, tmp_path: Path) -> None:
    import zarr

    rep = export_zarr([sim_episode], tmp_path / "d.zarr", rate_hz=10)
    root = zarr.open_group(str(tmp_path / "d.zarr"), mode="r")
    stamp = root["data/stamp_ns"][:]
    t_s = (stamp - T0_NS) * 1e-9
    # the grid starts at the later first sample (right, +3 ms) and steps 100 ms
    assert t_s[0] == pytest.approx(0.003) and np.allclose(np.diff(t_s), 0.1)
    assert len(stamp) == 30 == rep.steps and root["meta/episode_ends"][:].tolist() == [30]
    state, action = root["data/state"][:], root["data/action"][:]
    names = root.attrs["state_names"]
    assert state.shape == (30, 34) and action.shape == (30, 26)
    left_q0 = state[:, names.index("left/joint1")]
    assert np.allclose(left_q0, [q0_of(t) for t in t_s], atol=2e-4)  # interpolated between 100 Hz samples
    assert np.allclose(action[:, root.attrs["action_names"].index("left/joint1")], left_q0 + 0.1, atol=2e-4)
    img = root["data/img_front"][:]
    assert img.shape == (30, 8, 8, 3)
    assert img[:, 0, 0, 0].tolist() == [int(np.floor(t * 30 + 1e-6)) for t in t_s]  # latest frame at or before t
    force, impulse = root["data/tactile_force"][:], root["data/tactile_impulse"][:]
    expected_force = np.maximum(0.0, (t_s - 1.0) * 2000)
    assert np.allclose(force[:, 0], expected_force, atol=1.0)
    assert np.allclose(impulse[1:, 0], np.diff(expected_force), atol=1.5)
    points = root["data/tactile_points"][:]
    assert points.shape == (30, 30, 5)  # only the left hand has tactile here
    sites = root.attrs["tactile"]["sites"]  # names the points' rows: the left hand's 30 sensors
    assert len(sites) == 30 and all(s.startswith("left/") for s in sites)
    assert (points[:, 0, 3] == (force[:, 0] > FORCE_THRESHOLD)).all()
    assert (points[:, 0, 4] == (np.abs(impulse[:, 0]) > IMPULSE_THRESHOLD)).all()
    assert points[:, 0, 3].any() and not points[:, 0, 3].all()
    assert np.linalg.norm(points[0, 0, :3] - np.array([0.0, 0.4, 0.0])) < 1.5  # the left hand's FSR, in the world


def test_export_of_one_side_holds_only_its_columns(sim_episode: Path, tmp_path: Path) -> None:
    import zarr

    export_zarr([sim_episode], tmp_path / "both.zarr", rate_hz=10, images=False)
    export_zarr([sim_episode], tmp_path / "right.zarr", rate_hz=10, images=False, sides=("right",))
    both, right = (zarr.open_group(str(tmp_path / n), mode="r") for n in ("both.zarr", "right.zarr"))
    n = both["data/stamp_ns"].shape[0]  # the grid spans the sides exported: the right's runs a step longer here
    np.testing.assert_array_equal(right["data/stamp_ns"][:n], both["data/stamp_ns"][:])
    for what in ("state", "action"):
        names = right.attrs[f"{what}_names"]
        assert names == [n for n in both.attrs[f"{what}_names"] if n.startswith("right/")]
        cols = [both.attrs[f"{what}_names"].index(n) for n in names]
        np.testing.assert_array_equal(right[f"data/{what}"][:n], both[f"data/{what}"][:][:, cols])
    assert "data/tactile_force" not in right  # only the left hand has touch here
    with pytest.raises(ExportError, match="--sides"):
        export_zarr([sim_episode], tmp_path / "none.zarr", rate_hz=10, images=False, sides=("middle",))  # type: ignore[arg-type]


def test_export_names_another_robots_joints_and_places_its_sensors_from_its_file(tmp_path: Path) -> None:
    """A session of a robot file's robot (the xArm7 with LEAP hands: 16 hand joints, touch at its four
    fingertips) exports with that robot's joint names and the fingertips' world positions by its URDFs'
    kinematics, the robot read from the recording; read as the project's robot, it is a clear error."""
    import zarr
    from robot_files import xarm7_leap

    from bunny.robots.chain import ArmHandChain
    from bunny.robots.robotfile import load_robot
    from bunny_services.tools.episodes.export import ExportError

    path = xarm7_leap(tmp_path)
    robot = load_robot(path)
    n_hand = len(robot.hands["right"].full_joint_names)
    with InProcessRouter() as router:
        cfg = RecorderConfig(bus=router.client_config(), instance="t", output_dir=str(tmp_path / "rec"),
                             min_free_disk_mb=1, robot=str(path))
        with ServiceThread(Recorder, cfg) as svc:
            bus = router.client("sim")
            st = request(bus, "start", task="leap")
            pubs = {t: bus.publisher(t) for t in (keys.JOINT_STATE(side="right"), keys.TACTILE(side="right"))}
            wait_for(lambda: all(p.has_subscribers for p in pubs.values()), what="recorder subscriptions")
            for i in range(101):
                t_ns = T0_NS + i * STEP_NS
                q, qh = np.full(7, 0.1), np.full(n_hand, 0.2)
                pubs[keys.JOINT_STATE(side="right")].put(JointState(
                    side="right", stamp_ns=t_ns, seq=i, arm_q_rad=q, arm_dq_rad_s=np.zeros(7),
                    arm_effort_nm=np.zeros(7), hand_q_rad=qh, hand_dq_rad_s=np.zeros(n_hand),
                    hand_effort=np.zeros(n_hand)))
                pubs[keys.TACTILE(side="right")].put(TactileFrame(side="right", stamp_ns=t_ns, seq=i,
                                                                  fsr_counts=np.array([i, 0, 0, 0], np.uint16)))
            writer = svc.service.episodes.episode.writer
            wait_for(lambda: synthesised_written(writer) >= 202, timeout_s=20, what="every message written")
            request(bus, "stop", success=True)
    export_zarr([Path(st.path)], tmp_path / "d.zarr", images=False)
    root = zarr.open_group(str(tmp_path / "d.zarr"), mode="r")
    assert root.attrs["state_names"][:2] == ["right/joint1", "right/joint2"]
    assert root.attrs["state_names"][7:] == [f"right/{n}" for n in robot.hands["right"].full_joint_names]
    assert root.attrs["tactile"]["sites"] == [f"right/{t}" for t in robot.spec.hands["right"].fingertips]
    chain = ArmHandChain(robot, "right")
    tips = [T[:3, 3] for T in chain.world(np.full(7, 0.1), np.full(n_hand, 0.2), chain.sensor_frames)]
    assert np.allclose(root["data/tactile_points"][0, :, :3], tips, atol=1e-5)
    with pytest.raises(ExportError, match="4 touch sensors recorded on the right hand, the xarm7-ability robot has 30"):
        export_zarr([Path(st.path)], tmp_path / "e.zarr", images=False, robot=load_robot("xarm7-ability"))


def test_report_gives_table_3_metrics(sim_episode: Path) -> None:
    result = report([sim_episode])
    row = result["episodes"][0]
    assert row["success"] is True and row["ep_len"] == 30 and row["task"] == "sim"
    t = 0.003 + 0.1 * np.arange(30)
    q = np.array([[q0_of(x), q0_of(x - 0.003)] for x in t])  # left at t, right (zero offset in its own stamps)
    expected = np.linalg.norm(np.diff(q, axis=0), axis=1).mean()
    assert row["delta_qpos_rad"] == pytest.approx(expected, abs=1e-3)
    assert result["tasks"][0]["success"] == "1 / 1"


# ----------------------------------------------------------------------------- the command line
def test_record_export_report_and_recover_commands(recorder, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    router, svc, out = recorder
    connect = ["--connect", router.endpoint]
    assert record_cli([*connect, "start", "--task", "cli", "--operator", "bo"]) == 0
    assert record_cli([*connect, "start", "--task", "again"]) == 1  # refused: already recording
    bus = router.client("sim")
    sent = synthesise_episode(bus, duration_s=1.0)
    wait_for(lambda: synthesised_written(svc.service.episodes.episode.writer) >= sent, what="messages written")
    assert record_cli([*connect, "mark", "--success"]) == 0
    assert record_cli([*connect, "stop"]) == 0
    assert record_cli([*connect, "status"]) == 0
    files = list(out.glob("*.mcap"))
    assert export_cli([*map(str, files), "--out", str(tmp_path / "x.zarr")]) == 0
    assert report_cli([*map(str, files), "--json"]) == 0
    capsys.readouterr()
    assert report_cli(list(map(str, files))) == 0
    assert "cli" in capsys.readouterr().out
    assert recover_cli([str(files[0])]) == 0  # a complete file recovers completely
    assert "complete (nothing lost)" in capsys.readouterr().out


def test_the_foxglove_layout_shows_topics_the_recorder_writes(load_episode: dict) -> None:
    layout = json.loads((Path(__file__).parent.parent / "deploy" / "foxglove" / "layout.json").read_text())
    wanted = set()
    for cfg in layout["configById"].values():
        wanted |= set(cfg.get("topics", {}))
        if "imageTopic" in cfg.get("imageMode", {}):
            wanted.add(cfg["imageMode"]["imageTopic"])
        wanted |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        if "topicPath" in cfg:
            wanted.add(cfg["topicPath"].split(".")[0])
    with open(load_episode["path"], "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert wanted and wanted <= topics, wanted - topics


    def leaves(node):  # type: ignore[no-untyped-def]
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])  # every panel placed, none missing
