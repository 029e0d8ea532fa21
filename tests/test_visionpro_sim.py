"""The simulated Vision Pro: the app's behaviour on the wire, its scripts, replay and CLI."""

from __future__ import annotations

import itertools
import time

import grpc
import numpy as np
import pytest

from bunny import keys
from bunny.bus import Counters
from bunny.codec import encode
from bunny.messages import HandTrackingFrame
from bunny.visionpro import STREAM_METHOD, matrix_to_proto
from bunny.visionpro import handtracking_pb2 as pb
from bunny.visionpro.replay import ReplayError, ReplayWriter, read_replay
from bunny_services.pose_bridge.client import handshake
from bunny_services.pose_bridge.config import SanityLimits
from bunny_services.pose_bridge.tracking import FramePipeline
from bunny_services.tools.testing import ServiceProcess, free_tcp_port
from bunny_services.tools.visionpro_sim.config import SimulatorConfig
from bunny_services.tools.visionpro_sim.scripts import SCRIPTS, TRACKING_LOSS
from bunny_services.tools.visionpro_sim.simulator import ScriptedSource, Simulator, build_update, cli


def _collect(port: int, request: pb.HandUpdate, seconds: float) -> tuple[list[tuple[float, bytes]], grpc.StatusCode]:
    """Raw messages of one stream for ``seconds`` (or until it ends), with arrival times."""
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    call = channel.unary_stream(STREAM_METHOD, request_serializer=pb.HandUpdate.SerializeToString)(
        request, timeout=seconds, wait_for_ready=True)
    out: list[tuple[float, bytes]] = []
    code = grpc.StatusCode.OK
    try:
        for raw in call:
            out.append((time.monotonic(), raw))
    except grpc.RpcError as exc:
        code = exc.code()  # type: ignore[attr-defined]
    finally:
        channel.close()
    return out, code


def _sim(**kw: object) -> Simulator:
    return Simulator(SimulatorConfig(port=0, **kw))  # type: ignore[arg-type]


HELLO = handshake("127.0.0.1", 25000)


# ----------------------------------------------------------------------------- the app's behaviour
@pytest.mark.parametrize("n_left, n_right", [(27, 27), (25, 27), (27, 29)])
def test_an_update_written_as_wire_bytes_is_the_message_built_field_by_field(n_left: int, n_right: int) -> None:
    rng = np.random.default_rng(n_left + n_right)
    head, wrists = rng.normal(size=(4, 4)), {s: rng.normal(size=(4, 4)) for s in ("left", "right")}
    joints = {"left": rng.normal(size=(n_left, 4, 4)), "right": np.tile(np.eye(4), (n_right, 1, 1))}  # zeros too
    joints["left"][3, 1, 2] = np.nan

    def hand(side: str) -> pb.Hand:
        return pb.Hand(wristMatrix=matrix_to_proto(wrists[side]),
                       skeleton=pb.Skeleton(jointMatrices=[matrix_to_proto(T) for T in joints[side]]))

    built = build_update(head, wrists, joints)
    assert built == pb.HandUpdate(left_hand=hand("left"), right_hand=hand("right"), Head=matrix_to_proto(head))
    assert np.isnan(built.left_hand.skeleton.jointMatrices[3].m12)
    assert len(built.right_hand.skeleton.jointMatrices) == n_right


def test_streams_about_200_messages_a_second_of_which_about_90_are_new() -> None:
    with _sim(script="grasp", loop=True) as sim:
        msgs, code = _collect(sim.port, HELLO, seconds=2.5)
    assert code == grpc.StatusCode.DEADLINE_EXCEEDED  # still streaming when the client gave up
    window = [raw for t, raw in msgs if t >= msgs[0][0] + 0.5]  # skip the start-up
    span = msgs[-1][0] - (msgs[0][0] + 0.5)
    new = sum(a != b for a, b in itertools.pairwise(window)) + 1
    assert 150 <= len(window) / span <= 215
    assert 75 <= new / span <= 100
    assert len(set(window)) == new  # a repeat is the previous message, byte for byte


def test_an_old_client_without_the_handshake_gets_empty_updates_every_half_second() -> None:
    with _sim(script="idle", loop=True) as sim:
        msgs, _ = _collect(sim.port, pb.HandUpdate(), seconds=1.2)
        old, _ = _collect(sim.port, handshake("127.0.0.1", 20000), seconds=0.3)
    assert 2 <= len(msgs) <= 3 and all(raw == b"" for _, raw in msgs)  # HandUpdate() serialises to nothing
    assert np.diff([t for t, _ in msgs]).min() > 0.4
    assert old and all(raw == b"" for _, raw in old)


def test_a_webrtc_info_request_is_answered_once_and_closed() -> None:
    with _sim(script="idle", loop=True) as sim:
        msgs, code = _collect(sim.port, pb.HandUpdate(Head=pb.Matrix4x4(m00=999.0, m30=25000)), seconds=3.0)
    assert code == grpc.StatusCode.OK and len(msgs) == 1


def test_hands_are_identity_until_they_appear() -> None:
    with _sim(script="idle", loop=True) as sim:  # left appears at 0.3 s, right at 0.5 s
        msgs, _ = _collect(sim.port, HELLO, seconds=0.8)
    first, last = pb.HandUpdate.FromString(msgs[0][1]), pb.HandUpdate.FromString(msgs[-1][1])
    for hand in (first.left_hand, first.right_hand):
        assert (hand.wristMatrix.m00, hand.wristMatrix.m11, hand.wristMatrix.m22, hand.wristMatrix.m33) == (1, 1, 1, 1)
        assert hand.wristMatrix.m03 == hand.wristMatrix.m13 == hand.wristMatrix.m23 == 0
        assert len(hand.skeleton.jointMatrices) == 27
    assert last.left_hand.wristMatrix.m13 > 0.5 and last.right_hand.wristMatrix.m13 > 0.5  # at hand height


def test_a_lost_hand_freezes_its_wrist_and_joints_while_the_other_moves() -> None:
    source = ScriptedSource(SCRIPTS["tracking-loss"], new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=False)
    side, lost_from, lost_until = TRACKING_LOSS[0]
    assert side == "left"
    updates = {k: source.update(k) for k in range(int(1.5 * 90), int(3.5 * 90))}
    before = updates[int(lost_from * 90) - 1].left_hand.SerializeToString()
    for k, u in updates.items():
        t = k / 90
        if lost_from <= t < lost_until:
            assert u.left_hand.SerializeToString() == before  # frozen, bit for bit
        assert u.right_hand.SerializeToString() != updates.get(k - 1, u).right_hand.SerializeToString() \
            or k == min(updates)
    assert updates[int(lost_until * 90) + 1].left_hand.SerializeToString() != before


def test_without_loop_the_stream_ends_cleanly_after_the_recording(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "short.jsonl"
    _write_recording(path, n=27)  # 0.3 s at 90 Hz
    with _sim(replay=str(path)) as sim:
        msgs, code = _collect(sim.port, HELLO, seconds=5.0)
    assert code == grpc.StatusCode.OK
    assert 40 <= len(msgs) <= 80  # ~0.3 s at 200 messages/s


def test_the_server_stops_promptly_with_streams_open() -> None:
    sim = _sim(script="idle", loop=True).start()
    channel = grpc.insecure_channel(f"127.0.0.1:{sim.port}")
    call = channel.unary_stream(STREAM_METHOD, request_serializer=pb.HandUpdate.SerializeToString)(HELLO)
    next(iter(call))
    t0 = time.monotonic()
    sim.stop()
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(grpc.RpcError):
        for _ in call:
            pass
    channel.close()


# ----------------------------------------------------------------------------- scripts
@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_every_script_makes_valid_frames_with_both_hands_tracked(name: str) -> None:
    script = SCRIPTS[name]
    source = ScriptedSource(script, new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=True)
    counters = Counters()
    pipeline = FramePipeline(SanityLimits(), 0.2, counters)
    tracked = {"left": 0, "right": 0}
    n = int(script.duration_s * 90)
    for k in range(0, n, 6):  # every sixth pose keeps it fast
        frame = pipeline.process(source.update(k).SerializeToString(), k * 33_333_333)
        assert isinstance(frame, HandTrackingFrame), frame
        encode(frame)
        tracked["left"] += frame.left.tracked
        tracked["right"] += frame.right.tracked
    assert min(tracked.values()) > 0.5 * len(range(0, n, 6))
    again = ScriptedSource(script, new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=True)
    assert again.update(100).SerializeToString() == ScriptedSource(
        script, new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=True).update(100).SerializeToString()


def test_scripts_keep_the_hands_in_front_of_the_operator_at_reachable_heights() -> None:
    for script in SCRIPTS.values():
        for t in np.arange(0.0, script.duration_s, 0.25):
            scene = script.at(float(t), 0.5)
            for hand in (scene.left, scene.right):
                x, y, z = hand.T_avp_wrist[:3, 3]  # visionOS: x right, y up, z back
                assert -0.7 < z < -0.1 and 0.7 < y < 1.4 and abs(x) < 0.5, (script.name, t)


# ----------------------------------------------------------------------------- replay
def _write_recording(path: object, n: int) -> list[HandTrackingFrame]:
    source = ScriptedSource(SCRIPTS["pinch"], new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=True)
    pipeline = FramePipeline(SanityLimits(), 0.2, Counters())
    frames = []
    with ReplayWriter(path) as writer:  # type: ignore[arg-type]
        for k in range(100, 100 + n):
            frame = pipeline.process(source.update(k).SerializeToString(), 1_700_000_000_000_000_000 + k * 11_111_111)
            assert isinstance(frame, HandTrackingFrame)
            writer.write(frame)
            frames.append(frame)
    return frames


@pytest.mark.parametrize("suffix", [".jsonl", ".jsonl.gz"])
def test_a_replay_file_round_trips(tmp_path, suffix: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / f"rec{suffix}"
    frames = _write_recording(path, n=20)
    replayed = read_replay(path)
    assert len(replayed) == 20
    for f, r in zip(frames, replayed, strict=True):
        assert r.t_ns == f.receive_stamp_ns
        assert np.array_equal(r.T_avp_wrist["left"], f.left.T_avp_wrist)
        assert np.array_equal(r.T_wrist_joints["right"], f.right.T_wrist_joints)
        assert np.array_equal(r.T_avp_head, f.T_avp_head)


def test_a_recorder_mcap_with_hand_frames_replays(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from mcap.writer import Writer

    frames = _write_recording(tmp_path / "x.jsonl", n=5)
    path = tmp_path / "episode.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("bunny.HandTrackingFrame", "jsonschema", b"{}")
        channel = writer.register_channel("bunny/vision/hands", "msgpack", schema)
        for fr in frames:
            writer.add_message(channel, fr.receive_stamp_ns, encode(fr), fr.receive_stamp_ns)
        writer.finish()
    replayed = read_replay(path)
    assert [r.t_ns for r in replayed] == [f.receive_stamp_ns for f in frames]
    assert np.array_equal(replayed[2].T_wrist_joints["left"], frames[2].left.T_wrist_joints)


@pytest.mark.parametrize("content, problem", [
    ("", "header"),
    ('{"format": "other", "version": 1}\n', "header"),
    ('{"format": "bunny-avp-replay", "version": 1}\n{"t_ns": 1, "head": [1, 2]}\n', ":2:"),
    ('{"format": "bunny-avp-replay", "version": 1}\n', "no frames"),
])
def test_a_bad_replay_file_is_a_clear_error(tmp_path, content: str, problem: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "bad.jsonl"
    path.write_text(content)
    with pytest.raises(ReplayError, match=problem):
        read_replay(path)


# ----------------------------------------------------------------------------- the program
def test_list_scripts_and_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["--list-scripts"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SCRIPTS)
    assert cli(["--script", "no-such-script", "--port", "0"]) == 2
    assert "no-such-script" in capsys.readouterr().err
    assert cli(["--set", "rate_hz=-1", "--print-config"]) == 2


def test_the_program_serves_and_exits_cleanly_on_sigterm() -> None:
    port = free_tcp_port()
    args = ["visionpro-sim", "--script", "pinch", "--loop", "--rate", "100", "--port", str(port)]
    with ServiceProcess(args) as proc:
        proc.read_stdout_until(lambda line: "listening" in line, timeout_s=30)
        msgs, _ = _collect(port, HELLO, seconds=1.0)
        code, seconds = proc.terminate()
    assert 50 <= len(msgs) <= 110
    assert code == 0 and seconds < 2.0


def test_the_bridge_logic_sees_the_scripted_tracking_loss_intervals() -> None:
    source = ScriptedSource(SCRIPTS["tracking-loss"], new_pose_hz=90, tremor_mm=0.5, hand_scale=1.0, loop=False)
    pipeline = FramePipeline(SanityLimits(), tracking_lost_after_s=0.2, counters=Counters())
    lost_s = 0.2
    for k in range(0, int(7.5 * 90)):
        t = k / 90
        frame = pipeline.process(source.update(k).SerializeToString(), round(t * 1e9))
        assert isinstance(frame, HandTrackingFrame)
        for side in ("left", "right"):
            hidden = [(a, b) for s, a, b in TRACKING_LOSS if s == side and a <= t < b]
            tracked = getattr(frame, side).tracked
            if t < 0.2:  # before the hands first appear: identity
                assert not tracked
            elif hidden and t >= hidden[0][0] + lost_s + 0.02:
                assert not tracked, (side, t)
            elif not hidden and t >= 0.22:
                assert tracked, (side, t)


def test_an_episode_written_by_the_recorder_replays_exactly(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The recorder's own writer (JSON channels) is a replay source: the frames come back bit for bit."""
    from bunny_services.recorder.writer import EpisodeWriter, Item, WriterSettings

    frames = _write_recording(tmp_path / "x.jsonl", n=8)
    writer = EpisodeWriter(tmp_path / "episode.mcap", WriterSettings(min_free_disk_bytes=0, foxglove=False))
    writer.start({})
    for fr in frames:
        assert writer.submit(Item(keys.HAND_FRAMES.key, fr, fr.receive_stamp_ns, fr.receive_stamp_ns))
    writer.finish()
    replayed = read_replay(tmp_path / "episode.mcap")
    assert [r.t_ns for r in replayed] == [f.receive_stamp_ns for f in frames]
    for f, r in zip(frames, replayed, strict=True):
        assert np.array_equal(r.T_wrist_joints["right"], f.right.T_wrist_joints)
        assert np.array_equal(r.T_avp_wrist["left"], f.left.T_avp_wrist)
