"""The codec's fast path (bunny.codec_fast) keeps its contract: the reference's results on every input.

Encoding: the plan-written bytes equal ``packb([schema, major, minor, model_dump()])``.
Decoding: the typed path gives the reference's model, and every payload the reference path
(msgpack, then pydantic with per-field array validators) rejects is rejected with the same
DecodeError. Models the compiler does not fully understand get no plan; the pydantic internals the
fast path writes are all the state a model instance has.
"""

from __future__ import annotations

import copy
import random
import threading
from collections.abc import Callable
from typing import Annotated, Any, ClassVar

import msgpack
import numpy as np
import pydantic
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    RootModel,
    ValidationError,
    computed_field,
    field_serializer,
    field_validator,
    model_serializer,
    model_validator,
)
from strategies import examples, model_strategy

import bunny.codec as codec
import bunny.codec_fast as codec_fast
from bunny.arrays import WIRE_CONTEXT, ArraySpec, WireBatch, to_wire
from bunny.codec import DecodeError, decode, encode, reference_decode
from bunny.messages import (
    MESSAGE_TYPES,
    ArmJointCommand,
    CameraFrame,
    HandJointCommand,
    HandPose,
    HandTrackingFrame,
    HapticCommand,
    JointState,
    Message,
    PolicyTarget,
    TactileFrame,
)

FAST_DECODED = [cls for cls in MESSAGE_TYPES if codec_fast.decoder(cls) is not None]


def reference_encode(msg: Message) -> bytes:
    major, minor = type(msg).VERSION
    return msgpack.packb([type(msg).SCHEMA, major, minor, msg.model_dump()], use_bin_type=True)


def outcome(fn: Callable[[], Any]) -> tuple[str, Any]:
    try:
        return "ok", fn()
    except DecodeError as exc:
        return "error", (exc.message_type, exc.field, exc.problem)


def same_model(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return (type(b) is np.ndarray and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes() and a.flags.writeable == b.flags.writeable)
    if isinstance(a, BaseModel):
        return (type(a) is type(b) and list(a.__dict__) == list(b.__dict__)
                and a.model_fields_set == b.model_fields_set
                and a.__pydantic_extra__ == b.__pydantic_extra__ and a.__pydantic_private__ == b.__pydantic_private__
                and all(same_model(a.__dict__[k], b.__dict__[k]) for k in a.__dict__))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_model(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(same_model, a, b))
    return type(a) is type(b) and a == b


def assert_decodes_like_reference(payload: bytes, expected: type[Message] | None = None) -> tuple[str, Any]:
    fast = outcome(lambda: decode(payload, expected))
    ref = outcome(lambda: reference_decode(payload, expected))
    assert fast[0] == ref[0], (fast, ref)
    if fast[0] == "ok":
        assert same_model(fast[1], ref[1])
    else:
        assert fast[1] == ref[1]
    return fast


def frame(n_joints: int = 27, seed: int = 3) -> HandTrackingFrame:
    rng = np.random.default_rng(seed)

    def pose(k: int | None = None) -> np.ndarray:
        T = np.tile(np.eye(4), (1 if k is None else k, 1, 1))
        T[:, :3, :] = rng.normal(size=(len(T), 3, 4))
        return T[0] if k is None else T

    def hand() -> HandPose:
        return HandPose(tracked=True, T_world_wrist=pose(), T_avp_wrist=pose(), T_wrist_joints=pose(n_joints))

    return HandTrackingFrame(seq=1, capture_stamp_ns=2, receive_stamp_ns=3, left=hand(), right=hand(),
                             T_world_head=pose(), T_avp_head=pose())


def joint_state() -> JointState:
    q = np.linspace(-1, 1, 7)
    return JointState(side="right", stamp_ns=5, seq=6, arm_q_rad=q, arm_dq_rad_s=q, arm_effort_nm=q,
                      hand_q_rad=np.arange(10.0), hand_dq_rad_s=np.zeros(10), hand_effort=np.ones(10))


def test_the_hot_messages_have_plans() -> None:
    with_arrays = {HandTrackingFrame, JointState, ArmJointCommand, TactileFrame, HandJointCommand, HapticCommand,
                   PolicyTarget}
    assert set(FAST_DECODED) == with_arrays  # (the others have no arrays, or arrays in lists)
    assert all(codec_fast.encoder(cls) is not None for cls in (*with_arrays, CameraFrame))


def test_the_reference_encoder_is_model_dump_and_packb() -> None:
    for msg in (frame(), joint_state()):
        assert codec.reference_encode(msg) == reference_encode(msg) == encode(msg)


def test_the_pydantic_instance_state_the_fast_path_writes_is_all_a_model_has() -> None:
    """codec_fast._new_model writes a model's instance state itself (pydantic internals, listed at
    the top of shared/codec_fast.py): an installed pydantic must have exactly that state."""
    payload = encode(joint_state())
    msg = reference_decode(payload, JointState)
    state = msg.__getstate__()  # pickle's view: every piece of a model instance's state
    for name in codec_fast.INSTANCE_STATE:
        assert name in state and hasattr(msg, name), (
            f"pydantic {pydantic.VERSION}: a model instance has no {name}, which codec_fast._new_model "
            "sets (see the list at the top of shared/codec_fast.py): adapt it, or pin pydantic below this version")
    unknown = sorted(set(state) - set(codec_fast.INSTANCE_STATE))
    assert not unknown, (
        f"pydantic {pydantic.VERSION}: model instances also carry {unknown}, which codec_fast._new_model "
        "does not set (see the list at the top of shared/codec_fast.py)")
    fast = codec_fast.decode(payload, JointState)
    assert fast is not None and fast.__getstate__().keys() == state.keys() and same_model(fast, msg)


# ----------------------------------------------------------------------------- encoding
@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_encoding_is_byte_identical_to_model_dump_and_packb(cls: type[Message]) -> None:
    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(model_strategy(cls))
    def check(msg: Message) -> None:
        assert encode(msg) == reference_encode(msg)

    check()


def _odd_values() -> list[Message]:
    """Values a plan does not expect (built without validation, or non-canonical arrays)."""
    f = frame()
    q = np.arange(7.0)
    return [
        ArmJointCommand(side="left", stamp_ns=1, q_rad=np.arange(7, dtype=">f8")),  # converted on input
        ArmJointCommand.model_construct(side="left", stamp_ns=1, source_seq=-1, q_rad=q.astype(">f8")),
        ArmJointCommand.model_construct(side="left", stamp_ns=1, source_seq=-1, q_rad=np.arange(8.0)),
        ArmJointCommand.model_construct(side="left", stamp_ns=1, source_seq=-1, q_rad=q.astype("<f4")),
        ArmJointCommand.model_construct(side="left", stamp_ns=1.0, source_seq=-1, q_rad=q),  # float for int
        ArmJointCommand(side="left", stamp_ns=1, q_rad=np.arange(14.0)[::2]),  # not contiguous
        HandTrackingFrame.model_construct(**{**f.__dict__, "T_world_head": np.eye(4).T}),  # F order
        HandTrackingFrame.model_construct(**{**f.__dict__, "T_avp_head": np.zeros((2, 4, 4))}),
        HandTrackingFrame.model_construct(**{**f.__dict__, "left": f.left.model_dump()}),  # a dict
        TactileFrame(side="left", stamp_ns=1, seq=2, fsr_counts=np.arange(30, dtype=np.int64)),
    ]


@pytest.mark.filterwarnings("ignore:Pydantic serializer warnings")  # model_dump's, on these values
@pytest.mark.parametrize("msg", _odd_values(), ids=lambda m: type(m).__name__)
def test_unexpected_values_encode_exactly_as_model_dump_does(msg: Message) -> None:
    try:
        want = reference_encode(msg)
    except Exception as exc:  # the reference fails: encode fails the same way
        with pytest.raises(type(exc)):
            encode(msg)
        return
    assert encode(msg) == want


def test_a_model_dump_failure_still_raises_from_encode() -> None:
    broken = ArmJointCommand.model_construct(side="left", stamp_ns=1, source_seq=-1, q_rad=[1.0] * 7)
    with pytest.raises(Exception) as want:
        reference_encode(broken)
    with pytest.raises(type(want.value)):
        encode(broken)


def _in_threads(n: int, check: Callable[[int], bool], rounds: int = 300) -> list[int]:
    """Run ``check(i)`` ``rounds`` times in each of ``n`` threads at once; the i that failed."""
    bad: list[int] = []

    def work(i: int) -> None:
        for _ in range(rounds):
            if not check(i):
                bad.append(i)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return bad


def test_threads_encode_concurrently_without_mixing_bytes() -> None:
    msgs = [frame(seed=s) for s in range(4)] + [joint_state()]
    want = [reference_encode(m) for m in msgs]
    assert not _in_threads(len(msgs), lambda i: encode(msgs[i]) == want[i])


def test_threads_decode_concurrently_and_each_gets_its_own_message() -> None:
    msgs = [frame(seed=s) for s in range(4)] + [joint_state()]
    payloads = [encode(m) for m in msgs]
    assert not _in_threads(len(msgs), lambda i: encode(decode(payloads[i], type(msgs[i]))) == payloads[i])


# ----------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("cls", FAST_DECODED, ids=lambda c: c.__name__)
def test_fast_decoding_gives_the_reference_model(cls: type[Message]) -> None:
    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(model_strategy(cls))
    def check(msg: Message) -> None:
        kind, _ = assert_decodes_like_reference(encode(msg), cls)
        assert kind == "ok"

    check()


@pytest.mark.parametrize("cls", FAST_DECODED, ids=lambda c: c.__name__)
def test_the_fast_path_takes_every_valid_message_itself(cls: type[Message]) -> None:
    """(Not the reference path behind it: that would be correct, only slow.)"""

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(model_strategy(cls))
    def check(msg: Message) -> None:
        payload = encode(msg)
        assert same_model(codec_fast.decode(payload, cls), reference_decode(payload, cls))

    check()


def test_a_field_of_a_newer_minor_version_is_ignored_as_the_reference_ignores_it() -> None:
    env = msgpack.unpackb(encode(frame()))
    env[2] += 1
    env[3]["future"] = {"nested": [1, "two", b"3"]}
    env[3]["left"]["future"] = 4.5
    payload = msgpack.packb(env, use_bin_type=True)
    kind, msg = assert_decodes_like_reference(payload, HandTrackingFrame)
    assert kind == "ok" and same_model(msg, decode(encode(frame()), HandTrackingFrame))
    assert same_model(codec_fast.decode(payload, HandTrackingFrame), msg)  # taken by the fast path itself


def _with_unknown_field(value: Any, in_hand: bool = False) -> bytes:
    env = msgpack.unpackb(encode(frame()))
    env[2] += 1
    (env[3]["left"] if in_hand else env[3])["future"] = value
    return msgpack.packb(env, use_bin_type=True)


@pytest.mark.parametrize("in_hand", [False, True], ids=["in the message", "in a nested model"])
def test_an_unknown_field_msgpack_would_reject_is_rejected_as_the_reference_rejects_it(in_hand: bool) -> None:
    """msgspec skips unknown fields unchecked: what msgpack refuses in them still fails."""
    not_utf8 = _with_unknown_field("~~~~ marker ~~~~", in_hand).replace(b"~~~~ marker ~~~~", b"\xff\xfe" * 8)
    int_key = _with_unknown_field({1: "one"}, in_hand)  # msgpack takes only str and bytes map keys
    deep = _with_unknown_field({"a": [[1.5, {"b": b"x"}]], "c": None}, in_hand)  # valid: ignored
    for payload, want in ((not_utf8, "error"), (int_key, "error"), (deep, "ok")):
        kind, result = assert_decodes_like_reference(payload, HandTrackingFrame)
        assert kind == want, result
        if want == "error":
            assert codec_fast.decode(payload, HandTrackingFrame) is None and result[1] == "<envelope>"
        else:
            assert same_model(codec_fast.decode(payload, HandTrackingFrame), result)
    for bad in (2**63, "7"):  # an unknown field beside a known one that is wrong: the reference's error
        env = msgpack.unpackb(deep)
        env[3]["seq"] = bad
        assert assert_decodes_like_reference(msgpack.packb(env, use_bin_type=True), HandTrackingFrame)[0] == "error"


def _array_paths(body: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for key, value in body.items():
        if isinstance(value, dict) and set(value) == {"dtype", "shape", "data"}:
            out.append((*prefix, key))
        elif isinstance(value, dict):
            out.extend(_array_paths(value, (*prefix, key)))
    return out


def _get(node: Any, path: tuple[str, ...]) -> Any:
    for p in path:
        node = node[p]
    return node


def _bad_arrays(wire: dict[str, Any], rng: random.Random) -> list[Any]:
    """Wire maps that break one rule (or look like they might), around a valid ``wire``."""
    dtype, shape, data = wire["dtype"], wire["shape"], wire["data"]
    n = len(data) // 8 if dtype == "<f8" else 0
    out: list[Any] = [
        {**wire, "dtype": "<f4"}, {**wire, "dtype": ">f8"}, {**wire, "dtype": 8},
        {**wire, "data": data[:-1]}, {**wire, "data": data + b"\0" * 8}, {**wire, "data": data.decode("latin-1")},
        {**wire, "data": bytearray(data)}, {**wire, "extra": 1}, {k: v for k, v in wire.items() if k != "data"},
        {"dtype": dtype, "shape": shape, "dat": data}, list(wire.values()), None, data,
        {**wire, "shape": [*shape, 1]}, {**wire, "shape": shape[1:]}, {**wire, "shape": tuple(shape)},
        {**wire, "shape": [float(shape[0]), *shape[1:]]}, {**wire, "shape": [-shape[0], *shape[1:]]},
        {**wire, "shape": [True, *shape[1:]]}, {**wire, "shape": [shape[0], *map(float, shape[1:])]},
        {**wire, "shape": [2**63, *shape[1:]]}, {**wire, "shape": [0, *shape[1:]], "data": b""},
        {**wire, "shape": [-1, *shape[1:]]}, {**wire, "shape": "4x4"}, {**wire, "shape": None},
    ]
    if n:
        values = np.frombuffer(data, "<f8").copy()
        for bad in (np.nan, np.inf, -np.inf, -0.0, 1.0, 2.0, 1e308):
            v = values.copy()
            v[rng.randrange(n)] = bad
            out.append({**wire, "data": v.tobytes()})
            if n % 16 == 0:  # a pose: hit its last row
                v = values.copy()
                v[16 * rng.randrange(n // 16) + 12 + rng.randrange(4)] = bad
                out.append({**wire, "data": v.tobytes()})
    return out


def _bad_scalars() -> list[Any]:
    return [-1, 2**63, 2**64 - 1, 1.5, "7", True, None, b"x", [], {}, float("nan"), "left", "up", 0]


@pytest.mark.parametrize("msg", [frame(), frame(25), joint_state()], ids=["27 joints", "25 joints", "joint state"])
def test_every_single_defect_is_reported_as_the_reference_reports_it(msg: Message) -> None:
    rng = random.Random(7)
    env = msgpack.unpackb(encode(msg))
    body = env[3]
    cases = 0
    for path in _array_paths(body):
        for bad in _bad_arrays(_get(body, path), rng):
            mutated = copy.deepcopy(env)
            _get(mutated[3], path[:-1])[path[-1]] = bad
            assert_decodes_like_reference(msgpack.packb(mutated, use_bin_type=True), type(msg))
            cases += 1
    for path in [(k,) for k in body] + [("left", k) for k in body.get("left", {})]:
        for bad in [*_bad_scalars(), "<gone>"]:
            mutated = copy.deepcopy(env)
            parent = _get(mutated[3], path[:-1])
            if bad == "<gone>":
                parent.pop(path[-1])
            else:
                parent[path[-1]] = bad
            assert_decodes_like_reference(msgpack.packb(mutated, use_bin_type=True), type(msg))
            cases += 1
    assert cases > 200


def test_two_defects_at_once_are_reported_like_the_reference() -> None:
    rng = random.Random(11)
    env = msgpack.unpackb(encode(frame()))
    paths = _array_paths(env[3])
    errors = 0
    for _ in range(300):
        mutated = copy.deepcopy(env)
        for path in rng.sample(paths, 2):
            _get(mutated[3], path[:-1])[path[-1]] = rng.choice(_bad_arrays(_get(env[3], path), rng))
        if rng.random() < 0.5:
            mutated[3][rng.choice(["seq", "capture_stamp_ns", "receive_stamp_ns"])] = rng.choice(_bad_scalars())
        kind, _ = assert_decodes_like_reference(msgpack.packb(mutated, use_bin_type=True), HandTrackingFrame)
        errors += kind == "error"  # (some "defects" are valid values, e.g. 2.0 off the last row)
    assert errors > 250


def test_a_nan_in_one_pose_names_that_pose() -> None:
    env = msgpack.unpackb(encode(frame()))
    joints = np.frombuffer(env[3]["right"]["T_wrist_joints"]["data"]).copy()
    joints[16 * 20 + 5] = np.nan
    env[3]["right"]["T_wrist_joints"]["data"] = joints.tobytes()
    with pytest.raises(DecodeError) as info:
        decode(msgpack.packb(env), HandTrackingFrame)
    assert info.value.field == "right.T_wrist_joints" and "non-finite value at flat index 325" in info.value.problem


def test_a_negative_zero_in_a_last_row_is_still_not_homogeneous() -> None:
    env = msgpack.unpackb(encode(frame()))
    T = np.frombuffer(env[3]["T_avp_head"]["data"]).copy()
    T[12] = -0.0
    env[3]["T_avp_head"]["data"] = T.tobytes()
    with pytest.raises(DecodeError, match="last row") as info:
        decode(msgpack.packb(env), HandTrackingFrame)
    assert info.value.field == "T_avp_head"


def test_random_and_mutated_payloads_decode_like_the_reference() -> None:
    from test_codec import _mutations

    rng = random.Random(99)
    seeds = [encode(m) for cls in FAST_DECODED for m in examples(model_strategy(cls), 3)]
    seeds += [encode(frame()), encode(joint_state())]
    seeds += [_with_unknown_field({"a": [1, "two", b"3"]}), _with_unknown_field("text", in_hand=True)]
    results = {"ok": 0, "error": 0}
    for _ in range(3000):
        kind, _ = assert_decodes_like_reference(_mutations(rng, seeds))
        results[kind] += 1
    assert results["ok"] > 100 and results["error"] > 1000, results


def test_the_arrays_of_a_decoded_message_are_read_only_views() -> None:
    back = decode(encode(frame()), HandTrackingFrame)
    for arr in (back.T_world_head, back.left.T_wrist_joints, back.right.T_avp_wrist):
        assert not arr.flags.writeable and arr.flags.c_contiguous
        with pytest.raises(ValueError):
            arr[0, 0] = 1.0


def test_in_wire_form_an_array_field_takes_only_a_wire_map() -> None:
    good = frame()
    with pytest.raises(ValueError, match="non-finite"):  # from Python: validated as always
        HandTrackingFrame(**{**good.__dict__, "T_world_head": np.full((4, 4), np.nan)})
    body = msgpack.unpackb(encode(good))[3]
    body["T_world_head"] = np.eye(4)
    with pytest.raises(ValidationError, match="expected an array map"):
        HandTrackingFrame.model_validate(body, strict=True, context={WIRE_CONTEXT: True})


# ----------------------------------------------------------------------------- what gets a plan
_Q = Annotated[np.ndarray, ArraySpec("float64", (3,))]


class _Plain(Message):
    SCHEMA = "test.Plain"
    VERSION = (1, 0)
    stamp_ns: int
    q: _Q


class _FieldValidator(_Plain):
    @field_validator("q")
    @classmethod
    def _check(cls, v: np.ndarray) -> np.ndarray:
        return v


class _ModelValidator(_Plain):
    @model_validator(mode="before")
    @classmethod
    def _check(cls, v: Any) -> Any:
        return v


class _FieldSerializer(_Plain):
    @field_serializer("stamp_ns")
    def _dump(self, v: int) -> int:
        return v + 1


class _ModelSerializer(_Plain):
    @model_serializer
    def _dump(self) -> dict[str, Any]:
        return {}


class _Computed(_Plain):
    @computed_field  # type: ignore[prop-decorator]
    @property
    def twice(self) -> int:
        return 2 * self.stamp_ns


class _Private(_Plain):
    _cache: int = PrivateAttr(0)


class _PostInit(_Plain):
    def model_post_init(self, context: Any, /) -> None:
        pass


class _CustomInit(_Plain):
    def __init__(self, **data: Any) -> None:
        super().__init__(**data)


class _Alias(Message):
    SCHEMA = "test.Alias"
    VERSION = (1, 0)
    stamp_ns: int = Field(alias="stamp")
    q: _Q


class _Excluded(Message):
    SCHEMA = "test.Excluded"
    VERSION = (1, 0)
    stamp_ns: int = Field(exclude=True)
    q: _Q


class _ExtraAllowed(_Plain):
    model_config = ConfigDict(extra="allow")


class _Root(RootModel[int]):
    pass


class _NestedRoot(Message):
    SCHEMA = "test.NestedRoot"
    VERSION = (1, 0)
    stamp_ns: _Root
    q: _Q


class _ArrayInAList(Message):
    SCHEMA = "test.ArrayInAList"
    VERSION = (1, 0)
    stamp_ns: int
    qs: list[_Q]


_HOOKED = [_FieldValidator, _ModelValidator, _FieldSerializer, _ModelSerializer, _Computed, _Private, _PostInit,
           _CustomInit, _Alias, _Excluded, _ExtraAllowed, _NestedRoot, _ArrayInAList]


def test_a_model_without_hooks_gets_both_plans() -> None:
    assert codec_fast.encoder(_Plain) is not None and codec_fast.decoder(_Plain) is not None
    msg = _Plain(stamp_ns=3, q=np.arange(3.0))
    assert encode(msg) == reference_encode(msg)
    assert same_model(codec_fast.decode(encode(msg), _Plain), _Plain.model_validate(msg.model_dump()))


@pytest.mark.parametrize("cls", _HOOKED, ids=lambda c: c.__name__)
def test_a_model_with_any_hook_gets_no_plan(cls: type[Message]) -> None:
    """Validators, serializers, computed fields, private attributes, a post-init or an __init__,
    aliases, excluded fields, kept extras, a root model, an array in a list: the reference only."""
    assert codec_fast.encoder(cls) is None and codec_fast.decoder(cls) is None
    q = np.arange(3.0)
    msg = cls.model_validate({"stamp": 3, "q": q} if cls is _Alias else {"stamp_ns": 3, "qs": [q]}
                             if cls is _ArrayInAList else {"stamp_ns": 3, "q": q})
    assert encode(msg) == reference_encode(msg)


# ----------------------------------------------------------------------------- WireBatch
def _batch_validate(specs: list[ArraySpec], wires: list[Any]) -> list[np.ndarray] | None:
    """The field validators' structural checks, then WireBatch's value checks of all arrays at once."""
    arrays: list[np.ndarray] = []
    datas: list[bytes] = []
    try:
        for spec, wire in zip(specs, wires, strict=True):
            shape, data = spec._wire_parts(wire)
            arrays.append(np.ndarray(shape, spec.np_dtype, data))
            datas.append(data)
    except Exception:
        return None
    return arrays if WireBatch(tuple(specs)).values_ok(arrays, datas) else None


_SPECS = [
    ArraySpec("float64", (4, 4), homogeneous=True),
    ArraySpec("float64", (None, 4, 4), homogeneous=True),
    ArraySpec("float64", ((2, 3), 4, 4), homogeneous=True),
    ArraySpec("float64", (None,)),
    ArraySpec("float64", (3,), allow_nonfinite=True),
    ArraySpec("float32", (None, 2)),
    ArraySpec("uint16", (5,), bounds=(0, 4095)),
    ArraySpec("int32", (None, None)),
]


class _Info:
    context: ClassVar[dict[str, bool]] = {"bunny_wire": True}


def _reference_arrays(specs: list[ArraySpec], wires: list[Any]) -> list[np.ndarray] | None:
    try:
        return [spec._validate(wire, _Info())  # type: ignore[arg-type]
                for spec, wire in zip(specs, wires, strict=True)]
    except Exception:
        return None


@st.composite
def _wire_for(draw: st.DrawFn, spec: ArraySpec) -> Any:
    shape = [draw(st.integers(0, 4)) if n is None else draw(st.sampled_from((1, *n))) if isinstance(n, tuple)
             else n for n in spec.shape]
    count = int(np.prod(shape))
    if spec.np_dtype.kind == "f":
        values = draw(st.lists(st.sampled_from([0.0, 1.0, -0.0, 2.5, np.nan, np.inf, -np.inf, 1e308]),
                               min_size=count, max_size=count))
    else:
        values = draw(st.lists(st.sampled_from([0, 1, 7, 4095, 4096, 5000, 65535]), min_size=count, max_size=count))
    with np.errstate(over="ignore"):  # 1e308 as float32: inf, on purpose
        arr = np.array(values, dtype=spec.np_dtype).reshape(shape)
    if spec.homogeneous and draw(st.booleans()):
        arr[..., 3, :] = [0.0, 0.0, 0.0, 1.0]
    wire = to_wire(arr)
    mangle = draw(st.sampled_from(["none"] * 6 + ["shape", "dtype", "data", "keys"]))
    if mangle == "shape":
        wire["shape"] = draw(st.sampled_from([[], [*shape, 1], [float(n) for n in shape], [-1] * len(shape)]))
    elif mangle == "dtype":
        wire["dtype"] = draw(st.sampled_from(["<f8", "<f4", "<u2", "<i4", "|u1"]))
    elif mangle == "data":
        wire["data"] = wire["data"][: draw(st.integers(0, len(wire["data"])))]
    elif mangle == "keys":
        wire["extra"] = 0
    return wire


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_wire_batch_accepts_exactly_what_the_field_validators_accept(data: st.DataObject) -> None:
    specs = data.draw(st.lists(st.sampled_from(_SPECS), min_size=1, max_size=6))
    wires = [data.draw(_wire_for(spec)) for spec in specs]
    want = _reference_arrays(specs, wires)
    got = _batch_validate(specs, wires)
    assert (got is None) == (want is None)
    if got is not None and want is not None:
        assert all(same_model(g, w) for g, w in zip(got, want, strict=True))


def _crafted(spec: ArraySpec) -> list[tuple[dict[str, Any], bool]]:
    """Wire maps of ``spec``: a valid one, and one per value rule broken (with whether it is valid)."""
    shape = [2 if n is None else n[0] if isinstance(n, tuple) else n for n in spec.shape]
    base = np.zeros(shape, dtype=spec.np_dtype)
    if spec.homogeneous:
        base[..., 3, 3] = 1.0
    out = [(base, True)]

    def variant(index: int | tuple[Any, ...], value: float, valid: bool) -> None:
        v = base.copy()
        if isinstance(index, int):
            v.flat[index] = value
        else:
            v[index] = value
        out.append((v, valid))

    if spec.np_dtype.kind == "f":
        for bad in (np.nan, np.inf, -np.inf):
            variant(base.size // 2, bad, spec.allow_nonfinite)
    if spec.homogeneous:
        for bad in (-0.0, 0.5, 2.0):
            variant((..., 3, 0), bad, False)
    if spec.bounds is not None:
        low, high = spec.bounds
        variant(base.size - 1, high, True)
        variant(base.size - 1, high + 1, False)
        if low > np.iinfo(spec.np_dtype).min:
            variant(0, low - 1, False)
    return [(to_wire(v), valid) for v, valid in out]


@pytest.mark.parametrize("spec", _SPECS, ids=repr)
def test_wire_batch_applies_every_value_rule(spec: ArraySpec) -> None:
    pose = (_SPECS[0], to_wire(np.eye(4)))
    crafted = _crafted(spec)
    for wire, valid in crafted:
        assert (_reference_arrays([spec], [wire]) is not None) == valid
        for pairs in ([(spec, wire)], [pose, (spec, wire)], [(spec, wire), (spec, crafted[0][0])]):
            specs, wires = [p[0] for p in pairs], [p[1] for p in pairs]
            got = _batch_validate(specs, wires)
            assert (got is not None) == valid, (spec, wire)
            if got is not None:
                want = _reference_arrays(specs, wires)
                assert want is not None and all(same_model(g, w) for g, w in zip(got, want, strict=True))
