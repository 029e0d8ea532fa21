"""The recorder as a program: SIGTERM finishes the file, kill -9 then `bunny recover`; an independent reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from node_tools import node_tool

from bunny import keys
from bunny.bus import Bus, RequestError
from bunny.messages import CameraFrame, EpisodeRequest, EpisodeStatus, JointState, TactileFrame
from bunny_services.recorder.writer import EpisodeWriter, Item, WriterSettings
from bunny_services.tools.episodes.recover import recover
from bunny_services.tools.loadgen import nominal_streams
from bunny_services.tools.testing import InProcessRouter, ServiceProcess

READER_DIR = Path(__file__).parent / "mcap_reader"


def start_episode(bus: Bus, task: str, timeout_s: float = 20.0) -> EpisodeStatus:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return bus.request(keys.EPISODE_RPC, EpisodeRequest(action="start", task=task), timeout_s=2)
        except RequestError:  # the recorder is still starting
            assert time.monotonic() < deadline, "the recorder never answered"
            time.sleep(0.1)


def publish(bus: Bus, duration_s: float) -> list[tuple[int, int]]:
    """Tactile and joint states at 100 Hz; returns (seq, publish time ns) of the tactile stream."""
    tactile = bus.publisher(keys.TACTILE(side="left"))
    state = bus.publisher(keys.JOINT_STATE(side="left"))
    sent, t0, i = [], time.monotonic(), 0
    while time.monotonic() - t0 < duration_s:
        now = time.time_ns()
        tactile.put(TactileFrame(side="left", stamp_ns=now, seq=i, fsr_counts=np.full(30, i % 4096, np.uint16)))
        state.put(JointState(side="left", stamp_ns=now, seq=i, arm_q_rad=np.zeros(7), arm_dq_rad_s=np.zeros(7),
                             arm_effort_nm=np.zeros(7), hand_q_rad=np.zeros(10), hand_dq_rad_s=np.zeros(10),
                             hand_effort=np.zeros(10)))
        sent.append((i, now))
        i += 1
        time.sleep(max(0.0, t0 + i * 0.01 - time.monotonic()))
    return sent


def has_summary(path: Path) -> bool:
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except Exception:  # a cut-off file fails in several ways, depending on where it was cut
            return False


def recorder_args(router: InProcessRouter, out: Path) -> list[str]:
    return ["recorder", "--connect", router.endpoint, "--set", f"output_dir={out}", "--set", "min_free_disk_mb=1"]


def test_sigterm_finishes_the_episode_file(router: InProcessRouter, tmp_path: Path) -> None:
    with ServiceProcess(recorder_args(router, tmp_path)) as proc:
        bus = router.client("op")
        st = start_episode(bus, "sigterm")
        sent = publish(bus, 0.5)
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0
    with open(st.path, "rb") as f:
        reader = make_reader(f)  # a finished file: the indexed reader opens it
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        n = sum(1 for _ in reader.iter_messages(topics=["/bunny/robot/left/tactile"]))
    assert meta["episode_result"]["stopped_by"] == "shutdown"
    assert n >= len(sent) - 5  # what was still in flight when the signal came may be missing


def test_after_kill_9_recover_rebuilds_a_file_lacking_at_most_the_last_second(
        router: InProcessRouter, tmp_path: Path) -> None:
    with ServiceProcess(recorder_args(router, tmp_path)) as proc:
        bus = router.client("op")
        st = start_episode(bus, "killed")
        sent = publish(bus, 2.5)
        kill_ns = time.time_ns()
        os.kill(proc.proc.pid, signal.SIGKILL)
        proc.proc.wait(10)
    broken = Path(st.path)
    assert not has_summary(broken)  # the indexed reader cannot use it as it is
    rep = recover(broken)
    assert not rep.complete
    with open(rep.output, "rb") as f:
        reader = make_reader(f)
        seqs = sorted(json.loads(m.data)["seq"]
                      for _, _, m in reader.iter_messages(topics=["/bunny/robot/left/tactile"]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert seqs == list(range(len(seqs)))  # a gap-free prefix
    older_than_1s = [seq for seq, t in sent if t < kill_ns - 1_000_000_000]
    assert seqs[-1] >= older_than_1s[-1], f"lost more than the last second: kept {len(seqs)} of {len(sent)}"
    assert meta["episode"]["task"] == "killed" and "recovery" in meta


def _flood_cameras(bus: Bus, seconds: float, n_bytes: int = 2**20) -> int:
    """Incompressible 1 MiB camera frames as fast as the bus takes them: faster than the writer
    (JSON, zstd) writes them, so a backlog builds. Returns how many were sent."""
    pub = bus.publisher(keys.CAMERA(name="front"))
    rng = np.random.default_rng(0)
    blobs = [rng.bytes(n_bytes) for _ in range(8)]
    t_end, i = time.monotonic() + seconds, 0
    while time.monotonic() < t_end:
        pub.put(CameraFrame(camera="front", stamp_ns=time.time_ns(), seq=i, encoding="jpeg", width_px=640,
                            height_px=480, data=blobs[i % 8]))
        i += 1
    return i


def _statuses(bus: Bus) -> list[EpisodeStatus]:
    got: list[EpisodeStatus] = []
    bus.subscribe(keys.RECORDER_STATUS, lambda r: got.append(r.msg))
    return got


@pytest.mark.parametrize("kill_during_the_drain", [False, True])
def test_under_a_backlog_a_stop_fits_the_service_managers_deadline_and_keeps_all_it_acknowledged(
        router: InProcessRouter, tmp_path: Path, kill_during_the_drain: bool) -> None:
    """finish waited up to 30 s for the writer, longer than systemd's TimeoutStopSec=10 and
    compose's 10 s grace: a stop under a backlog could be killed mid-finalise."""
    args = [*recorder_args(router, tmp_path), "--set", "queue_max_mb=4096", "--set", "status_period_s=0.1"]
    with ServiceProcess(args) as proc:
        bus = router.client("op")
        statuses = _statuses(bus)
        st = start_episode(bus, "backlog")
        sent = _flood_cameras(bus, 3.0)
        time.sleep(0.3)
        acknowledged = max(s.messages_on_disk for s in statuses if s.state == "recording")
        assert statuses[-1].messages < sent, "no backlog: the test proves nothing"
        t0 = time.monotonic()
        proc.proc.send_signal(signal.SIGTERM)
        if kill_during_the_drain:
            time.sleep(1.0)
            os.kill(proc.proc.pid, signal.SIGKILL)
        code = proc.proc.wait(30)
        stopped_s = time.monotonic() - t0
    path = Path(st.path)
    if kill_during_the_drain:
        assert code == -signal.SIGKILL and not has_summary(path)
        path = Path(recover(path).output)
    else:
        assert code == 0 and stopped_s < 9.0, stopped_s  # within the 10 s systemd and compose give it
    with open(path, "rb") as f:
        frames = sum(1 for _ in make_reader(f).iter_messages(topics=["/bunny/robot/camera/front"]))
    assert frames >= acknowledged, (frames, acknowledged)
    if not kill_during_the_drain:
        with open(path, "rb") as f:
            result = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["episode_result"]
        assert int(result["messages"]) + int(result["dropped"]) >= frames  # the undrained rest is counted


def _reader() -> list[str]:
    return node_tool(READER_DIR, "read.mjs", "@mcap/core", "the independent TypeScript reader (@mcap/core)")


def test_an_independent_reader_opens_recorded_and_recovered_files(tmp_path: Path) -> None:
    cmd = _reader()
    path = tmp_path / "full.mcap"
    w = EpisodeWriter(path, WriterSettings(min_free_disk_bytes=0, chunk_size_bytes=4096))
    w.start({"episode": {"task": "reader"}}, {"config/recorder.yaml": b"a: 1\n"})
    now = time.time_ns()
    for i in range(40):  # every stream of the system mix, 40 times
        for stream in nominal_streams(cameras=True, jpeg=b"\xff\xd8 not really a jpeg"):
            w.submit(Item(stream.key, stream.make(i, now + i * 10_000_000), None, now + i * 10_000_000))
    w.finish({"episode_result": {"success": "true"}})
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # as if killed two thirds of the way through
    recovered = Path(recover(cut).output)
    out = subprocess.run([*cmd, str(path), str(recovered)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    full, rec = (json.loads(line) for line in out.stdout.splitlines())
    assert full["messages"] == w.messages + w.viz_messages and full["profile"] == "bunny"
    assert full["metadata"] == ["episode", "episode_result"] and full["attachments"] == ["config/recorder.yaml"]
    for ch in full["channels"]:
        assert (ch["messageEncoding"], ch["schemaEncoding"]) in {("json", "jsonschema"), ("protobuf", "protobuf")}
        assert ch["jsonInvalid"] == 0 and ch["messages"] > 0
    assert 0 < rec["messages"] < full["messages"] and "recovery" in rec["metadata"]
