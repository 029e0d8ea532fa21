"""The codec: every message round-trips; every bad payload raises DecodeError and nothing else."""

from __future__ import annotations

import random
import re
import time
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from strategies import examples, model_strategy

from bunny.codec import REGISTRY, DecodeError, decode, encode
from bunny.messages import (
    MESSAGE_TYPES,
    ArmJointCommand,
    CameraFrame,
    HandPose,
    HandTrackingFrame,
    Message,
    TactileFrame,
)


def _equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, BaseModel):
        return type(a) is type(b) and all(_equal(getattr(a, f), getattr(b, f)) for f in type(a).model_fields)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b and type(a) is type(b)


def two_hand_frame(n_joints: int = 27, seq: int = 7) -> HandTrackingFrame:
    rng = np.random.default_rng(seq)

    def pose() -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3)
        return T

    def hand(tracked: bool) -> HandPose:
        joints = np.tile(np.eye(4), (n_joints, 1, 1))
        joints[:, :3, 3] = rng.normal(scale=0.05, size=(n_joints, 3))
        return HandPose(tracked=tracked, T_world_wrist=pose(), T_avp_wrist=pose(), T_wrist_joints=joints)

    return HandTrackingFrame(seq=seq, capture_stamp_ns=1_000, receive_stamp_ns=2_000,
                             left=hand(True), right=hand(False), T_world_head=pose(), T_avp_head=pose())


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_every_message_round_trips(cls: type[Message]) -> None:
    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(model_strategy(cls))
    def check(msg: Message) -> None:
        back = decode(encode(msg), cls)
        assert _equal(msg, back)
        assert _equal(decode(encode(msg)), back)  # schema lookup without an expected type

    check()


def test_every_message_names_its_schema_and_version_in_the_payload() -> None:
    for cls in MESSAGE_TYPES:
        assert REGISTRY[cls.SCHEMA] is cls
        assert cls.SCHEMA.startswith("bunny.") and len(cls.VERSION) == 2
    name, major, minor, _ = msgpack.unpackb(encode(two_hand_frame()))
    assert (name, major, minor) == ("bunny.HandTrackingFrame", *HandTrackingFrame.VERSION)


def test_arrays_travel_as_raw_little_endian_bytes_not_lists() -> None:
    body = msgpack.unpackb(encode(two_hand_frame()))[3]
    joints = body["left"]["T_wrist_joints"]
    assert joints["dtype"] == "<f8" and joints["shape"] == [27, 4, 4]
    assert isinstance(joints["data"], bytes) and len(joints["data"]) == 27 * 16 * 8


def test_big_endian_arrays_are_sent_little_endian() -> None:
    q = np.arange(7, dtype=">f8")
    back = decode(encode(ArmJointCommand(side="left", stamp_ns=1, q_rad=q)), ArmJointCommand)
    assert back.q_rad.dtype.str == "<f8" and np.array_equal(back.q_rad, np.arange(7))


def test_a_25_joint_skeleton_is_accepted_and_26_is_not() -> None:
    assert decode(encode(two_hand_frame(25)), HandTrackingFrame).left.T_wrist_joints.shape == (25, 4, 4)
    with pytest.raises(ValueError, match=re.escape("shape must be (25|27, 4, 4), got (26, 4, 4)")):
        two_hand_frame(26)


# ----------------------------------------------------------------------------- bad payloads
def _mutated_body(mutate) -> bytes:  # type: ignore[no-untyped-def]
    env = msgpack.unpackb(encode(two_hand_frame()))
    mutate(env)
    return msgpack.packb(env, use_bin_type=True)


def _nan(env: list) -> None:
    env[3]["left"]["T_world_wrist"]["data"] = np.full((4, 4), np.nan).tobytes()


def _inf(env: list) -> None:
    T = np.eye(4)
    T[0, 3] = np.inf
    env[3]["right"]["T_wrist_joints"]["data"] = np.tile(T, (27, 1, 1)).tobytes()


def _set(path: tuple, value: object):  # type: ignore[no-untyped-def]
    def mutate(env: list) -> None:
        node = env
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return mutate


BAD_PAYLOADS = {
    "truncated": (encode(two_hand_frame())[:-9], "<envelope>", "not msgpack"),
    "not msgpack at all": (b"\xc1\xc1", "<envelope>", "not msgpack"),
    "empty": (b"", "<envelope>", "not msgpack"),
    "not an envelope": (msgpack.packb({"a": 1}), "<envelope>", "expected [schema"),
    "unknown schema": (_mutated_body(_set((0,), "bunny.Nope")), "<envelope>", "unknown schema"),
    "unknown major version": (_mutated_body(_set((1,), 9)), "<envelope>", "major version 9"),
    "wrong type": (_mutated_body(_set((3, "seq"), "7")), "seq", "integer"),
    "bool for int": (_mutated_body(_set((3, "seq"), True)), "seq", "integer"),
    "missing field": (_mutated_body(lambda e: e[3].pop("left")), "left", "required"),
    "wrong shape": (_mutated_body(_set((3, "T_world_head", "shape"), [2, 8])), "T_world_head", "shape must be (4, 4)"),
    "wrong dtype": (_mutated_body(_set((3, "T_world_head", "dtype"), "<f4")), "T_world_head", "dtype must be <f8"),
    "short data": (_mutated_body(_set((3, "T_world_head", "data"), b"\0" * 8)), "T_world_head", "needs 128 bytes"),
    "array as list": (_mutated_body(_set((3, "T_world_head"), np.eye(4).tolist())), "T_world_head", "array map"),
    "NaN": (_mutated_body(_nan), "left.T_world_wrist", "non-finite"),
    "inf": (_mutated_body(_inf), "right.T_wrist_joints", "non-finite"),
    "not homogeneous": (
        _mutated_body(_set((3, "T_world_head", "data"), np.ones((4, 4)).tobytes())), "T_world_head", "last row"),
    "negative stamp": (_mutated_body(_set((3, "receive_stamp_ns"), -1)), "receive_stamp_ns", "greater than or equal"),
}


@pytest.mark.parametrize("case", BAD_PAYLOADS, ids=list(BAD_PAYLOADS))
def test_bad_payload_raises_decode_error_naming_type_field_and_problem(case: str) -> None:
    payload, field, problem = BAD_PAYLOADS[case]
    with pytest.raises(DecodeError) as info:
        decode(payload, HandTrackingFrame)
    err = info.value
    assert err.message_type == "bunny.HandTrackingFrame"
    assert err.field == field
    assert problem in err.problem, err.problem


def test_a_message_of_another_type_is_rejected() -> None:
    with pytest.raises(DecodeError, match=r"got a bunny\.HandTrackingFrame"):
        decode(encode(two_hand_frame()), TactileFrame)


def test_fsr_counts_above_12_bits_are_rejected() -> None:
    msg = TactileFrame(side="left", stamp_ns=1, seq=0, fsr_counts=np.zeros(30, np.uint16))
    env = msgpack.unpackb(encode(msg))
    env[3]["fsr_counts"]["data"] = np.full(30, 4096, "<u2").tobytes()
    with pytest.raises(DecodeError, match="values must lie in"):
        decode(msgpack.packb(env), TactileFrame)


def _mutations(rng: random.Random, seeds: list[bytes]) -> bytes:
    data = bytearray(rng.choice(seeds))
    kind = rng.randrange(6)
    if kind == 0 and data:  # flip bits
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncate
        del data[rng.randrange(len(data) + 1):]
    elif kind == 2:  # insert random bytes
        pos = rng.randrange(len(data) + 1)
        data[pos:pos] = rng.randbytes(rng.randint(1, 16))
    elif kind == 3:  # overwrite a run with msgpack type markers (lengths, maps, arrays)
        pos = rng.randrange(len(data) or 1)
        data[pos:pos + 4] = bytes(rng.choice([0xDC, 0xDD, 0xDE, 0xDF, 0xC6, 0xC5, 0xCF, 0xFF]) for _ in range(4))
    elif kind == 4:  # splice two payloads
        other = rng.choice(seeds)
        data = data[: rng.randrange(len(data) + 1)] + other[rng.randrange(len(other) + 1):]
    else:  # pure random bytes
        data = bytearray(rng.randbytes(rng.randint(0, 64)))
    return bytes(data)


def test_ten_thousand_random_and_mutated_payloads_raise_only_decode_error() -> None:
    rng = random.Random(1234)
    seeds = [encode(msg) for cls in MESSAGE_TYPES for msg in examples(model_strategy(cls), 3)]
    seeds.append(encode(two_hand_frame()))
    accepted = rejected = 0
    for _ in range(10_000):
        payload = _mutations(rng, seeds)
        try:
            msg = decode(payload)
        except DecodeError as exc:
            rejected += 1
            assert exc.message_type and exc.field and exc.problem  # names the type, the field, the problem
            continue
        accepted += 1  # some mutations stay valid (e.g. a flipped bit in a float): then a valid message
        assert _equal(decode(encode(msg)), msg)
    assert rejected > 5_000 and accepted > 0, (accepted, rejected)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_arbitrary_bytes_raise_only_decode_error(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError as exc:
        assert str(exc).startswith(f"{exc.message_type}.{exc.field}: ")
        return
    assert _equal(decode(encode(msg)), msg)  # whatever is accepted is a message that round-trips


# ----------------------------------------------------------------------------- hostile sizes
def _empties(cls: type[Message], n_bytes: int, field: str = "extra") -> bytes:
    """A payload of ``cls`` whose body holds ``n_bytes`` of empty msgpack arrays (one byte each:
    the costliest input per byte for a parser that builds objects)."""
    head = msgpack.packb([cls.SCHEMA, cls.VERSION[0], cls.VERSION[1], {field: []}])
    n = max(0, n_bytes - len(head) - 5)
    return msgpack.packb([cls.SCHEMA, cls.VERSION[0], cls.VERSION[1], {field: [[] for _ in range(n)]}])


def _cost(payload: bytes, cls: type[Message] | None) -> tuple[float, int]:
    """(CPU seconds, peak bytes allocated) of one decode (rejected, or accepted: the junk sits in
    an unknown field of a type whose fields are all optional). CPU time, not wall time: a loaded
    machine's preemption is not the decoder's cost; and the least of three, as CPU time on a
    loaded machine still swells (a CI run under the suite's load once took 0.32 s for what takes
    0.06-0.11 s alone), while a decoder whose cost grew with the input would exceed it each time."""

    def once() -> None:
        try:
            decode(payload, cls)
        except DecodeError:
            pass

    seconds = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        once()
        seconds = min(seconds, time.process_time() - t0)
    tracemalloc.start()
    try:
        once()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return seconds, peak


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_a_payload_over_its_types_limit_is_refused_before_parsing(cls: type[Message]) -> None:
    hostile = _empties(cls, cls.MAX_BYTES + 1024)  # 4 MiB of these took 1.65 s and 350 MiB before
    for expected in (cls, None):  # as its subscribers and as the recorder (any type) decode it
        seconds, peak = _cost(hostile, expected)
        assert seconds < 0.02 and peak < 64 * 2**10, (seconds, peak)
    with pytest.raises(DecodeError, match="exceeds the"):
        decode(hostile, cls)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("field", ["extra", "stamp_ns"])
def test_decoding_costs_a_bounded_time_and_memory_per_input_byte(cls: type[Message], field: str) -> None:
    """At its type's limit a hostile body (in an unknown field, or a known one) costs at most ~80 B
    per byte and, generously, 3 µs of CPU (~0.5 µs measured), and the reference parser never sees
    more than 64 KiB: at worst ~0.3 s and 5 MiB for any type (a camera frame's 16 MiB are parsed by
    its typed layout alone; before the limits, 4 MiB took 1.65 s and 350 MiB)."""
    hostile = _empties(cls, cls.MAX_BYTES - 64, field)
    seconds, peak = _cost(hostile, cls)
    parsed = min(len(hostile), 64 * 2**10)  # what reaches a parser that builds objects
    assert peak <= 80 * parsed + 256 * 2**10, (len(hostile), peak)
    assert seconds <= 3e-6 * parsed + 0.1 + 2e-8 * len(hostile), (len(hostile), seconds)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_every_valid_message_fits_well_inside_its_types_limit(cls: type[Message]) -> None:
    largest = max(len(encode(m)) for m in examples(model_strategy(cls), 30))
    assert largest <= cls.MAX_BYTES / 2, (largest, cls.MAX_BYTES)
    assert len(encode(two_hand_frame())) <= HandTrackingFrame.MAX_BYTES / 4


def test_a_large_camera_frame_round_trips_through_its_typed_layout() -> None:
    frame = CameraFrame(camera="front", stamp_ns=1, seq=2, encoding="png", width_px=1920, height_px=1080,
                        data=bytes(range(256)) * (8 * 2**20 // 256))
    assert _equal(decode(encode(frame), CameraFrame), frame) and _equal(decode(encode(frame)), frame)
    bad = msgpack.packb([CameraFrame.SCHEMA, 1, 0, {**frame.model_dump(), "width_px": 0}])
    with pytest.raises(DecodeError, match="width_px"):
        decode(bad, CameraFrame)
