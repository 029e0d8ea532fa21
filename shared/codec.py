"""The one codec of bunny-teleop: typed messages <-> msgpack bytes.

Payload layout (msgpack): ``[schema_name, major, minor, body]`` where ``body`` is the map of the
message's fields and arrays are ``{dtype, shape, data}`` maps (see :mod:`bunny.arrays`).

Every decode failure, whatever its cause (truncated bytes, wrong types or shapes, NaN, unknown
schema or major version), raises :class:`DecodeError`, which names the message type, the field
and the problem. Nothing else escapes :func:`decode`.

Speed (a two-hand frame goes out at ~90 Hz and several services decode it): each message type
gets plans compiled once from its models' field specs. The encoder plan writes the msgpack bytes
from precomputed pieces (keys, array headers) instead of ``model_dump`` + ``packb``: the same
bytes, since msgpack is compositional. The decoder plan validates all arrays of a message at once
(:class:`bunny.arrays.WireBatch`) and lets pydantic validate the rest exactly as before, the
arrays handed in already checked. Any value a plan does not expect, and any invalid payload,
takes the reference path (``model_dump``; pydantic with per-field array validators), which
therefore decides every error.
"""

from __future__ import annotations

import math
import threading
import types
import typing
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from bunny.arrays import (
    _WIRE_DTYPE,
    PREVALIDATED_CONTEXT,
    WIRE_CONTEXT,
    ArraySpec,
    WireBatch,
    to_wire,
)
from bunny.messages import MESSAGE_TYPES, Message

M = TypeVar("M", bound=Message)

#: Every message type by schema name.
REGISTRY: dict[str, type[Message]] = {cls.SCHEMA: cls for cls in MESSAGE_TYPES}

_WIRE = {WIRE_CONTEXT: True}
_MAX_PAYLOAD_BYTES = 128 * 2**20


class DecodeError(ValueError):
    """A payload that is not a valid message. ``field`` is a dotted path or ``"<envelope>"``."""

    def __init__(self, message_type: str, field: str, problem: str) -> None:
        super().__init__(f"{message_type}.{field}: {problem}")
        self.message_type = message_type
        self.field = field
        self.problem = problem


def encode(msg: Message) -> bytes:
    """Serialise a message with its schema name and version."""
    cls = type(msg)
    plan = _encoder(cls)
    packer = _packer()
    if plan is not None:
        pieces = [plan.envelope]
        try:
            plan.write(msg, pieces, packer)
            return b"".join(pieces)
        except Exception:  # a value the plan does not expect: model_dump handles (or reports) it
            pass
    major, minor = cls.VERSION
    return packer.pack([cls.SCHEMA, major, minor, msg.model_dump()])  # = packb(..., use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    """Parse and validate a payload. With ``expected``, any other schema is an error.

    Raises:
        DecodeError: for any invalid payload.
    """
    want = expected.SCHEMA if expected is not None else "<any>"
    if len(data) > _MAX_PAYLOAD_BYTES:
        raise DecodeError(want, "<envelope>", f"payload of {len(data)} bytes exceeds the limit")
    try:
        envelope = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises many types for corrupt input
        raise DecodeError(want, "<envelope>", f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not (isinstance(envelope, list) and len(envelope) == 4):
        raise DecodeError(want, "<envelope>", "expected [schema, major, minor, body]")
    name, major, minor, body = envelope
    if not isinstance(name, str):
        raise DecodeError(want, "<envelope>", f"schema name must be a string, got {type(name).__name__}")
    cls = REGISTRY.get(name)
    if cls is None:
        raise DecodeError(want, "<envelope>", f"unknown schema {name[:64]!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(want, "<envelope>", f"got a {name} message")
    if type(major) is not int or type(minor) is not int:
        raise DecodeError(name, "<envelope>", "version must be two integers")
    if major != cls.VERSION[0]:
        raise DecodeError(name, "<envelope>", f"unsupported major version {major} (reader knows {cls.VERSION[0]})")
    if not isinstance(body, dict):
        raise DecodeError(name, "<envelope>", f"body must be a map, got {type(body).__name__}")
    context: dict[str, Any] | None = None
    plan = _decoder(cls)
    if plan is not None:
        try:
            context = plan.prevalidate(body)
        except Exception:  # defensive: the reference path below decides
            context = None
    try:
        # (model_validate without its Python wrapper; ``_WIRE``: the field validators check arrays)
        return cls.__pydantic_validator__.validate_python(  # type: ignore[no-any-return]
            body, strict=True, context=context or _WIRE)
    except ValidationError as exc:
        raise _from_validation(name, exc) from None
    except Exception as exc:  # defensive: a validator bug must not escape as another type
        raise DecodeError(name, "<body>", f"{type(exc).__name__}: {exc}") from None


def _from_validation(name: str, exc: ValidationError) -> DecodeError:
    errors = exc.errors(include_url=False, include_input=False)
    first: dict[str, Any] = errors[0] if errors else {"loc": (), "msg": str(exc)}
    field = ".".join(str(part) for part in first["loc"]) or "<body>"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return DecodeError(name, field, f"{first['msg']}{more}")


# --------------------------------------------------------------------------- per-type plans
# Compiled once per message type from its models' field specs. A type the compiler does not
# fully understand (custom validators or serializers, aliases, arrays or models inside
# containers...) gets no plan and always takes the reference path.

#: A model's arrays: (keys of its array fields, ((key, tree) of each nested model with arrays)).
_Tree = tuple[tuple[str, ...], tuple[tuple[str, "_Tree"], ...]]


class _Decoder:
    """Finds a message type's arrays in a received body and validates them as one batch."""

    def __init__(self, tree: _Tree, keys: tuple[str, ...], specs: tuple[ArraySpec, ...]) -> None:
        self._tree = tree
        self._keys = keys  # of every array, in the order _collect finds them
        self._specs = specs
        self._batch = WireBatch(specs)

    def prevalidate(self, body: dict[str, Any]) -> dict[str, Any] | None:
        """Replace the wire maps in ``body`` by checked arrays; the context that accepts them.

        None (``body`` untouched) if an array is missing, malformed or invalid: then the field
        validators run on the wire maps as they always did and report the problem.
        """
        nodes: list[dict[str, Any]] = []
        wires: list[Any] = []
        if not _collect(self._tree, body, nodes, wires):
            return None
        arrays = self._batch.validate(wires)
        if arrays is None:
            return None
        for node, key, arr in zip(nodes, self._keys, arrays, strict=True):
            node[key] = arr  # our own freshly unpacked body
        return {WIRE_CONTEXT: True, PREVALIDATED_CONTEXT: dict(zip(map(id, arrays), self._specs, strict=True))}


def _collect(tree: _Tree, node: dict[str, Any], nodes: list[Any], wires: list[Any]) -> bool:
    """Append the parent and the wire map of every array of ``tree``; False if one is not a map."""
    array_keys, model_keys = tree
    for key in array_keys:
        wire = node.get(key)
        if type(wire) is not dict:
            return False
        nodes.append(node)
        wires.append(wire)
    for key, sub in model_keys:
        child = node.get(key)
        if type(child) is not dict or not _collect(sub, child, nodes, wires):
            return False
    return True


_PLAIN, _ARRAY, _FIXED_ARRAY, _MODEL = "plain", "array", "fixed array", "model"


class _Encoder:
    """Writes one model as msgpack: the bytes ``packb(model.model_dump())`` gives.

    msgpack is compositional (a map is its header, then each key and value packed on its own),
    so the pieces can be precomputed: the map header, each field's packed name and, for a fixed
    dtype and shape, the wire map of an array up to its raw bytes. Values: a scalar of an expected
    exact type, packed as is (model_dump returns it unchanged); an array, as :func:`to_wire`
    gives it; a nested model, recursively.
    """

    def __init__(self, cls: type[BaseModel], fields: list[tuple[str, str, Any]], packer: msgpack.Packer) -> None:
        self.cls = cls
        self._header = packer.pack_map_header(len(fields))
        self._fields = tuple((name, packer.pack(name), kind, arg) for name, kind, arg in fields)
        self.envelope = b""
        if issubclass(cls, Message):  # top level: [schema, major, minor, body]
            major, minor = cls.VERSION
            self.envelope = packer.pack_array_header(4) + b"".join(map(packer.pack, (cls.SCHEMA, major, minor)))

    def write(self, model: BaseModel, out: list[bytes], packer: msgpack.Packer) -> None:
        """Append the pieces of ``model``; raises on a value of a type the plan does not expect."""
        values = model.__dict__
        out.append(self._header)
        for name, key, kind, arg in self._fields:
            value = values[name]
            out.append(key)
            if kind is _PLAIN:
                if type(value) not in arg:
                    raise TypeError(name)
                out.append(packer.pack(value))
            elif kind is _FIXED_ARRAY:
                spec, header = arg
                if type(value) is np.ndarray and value.shape == spec.shape and value.dtype == spec.np_dtype:
                    out.append(header)
                    out.append(value.tobytes())  # C order, as to_wire
                else:  # what model_dump gives for any other value
                    out.append(packer.pack(to_wire(value)))
            elif kind is _ARRAY:
                out.append(packer.pack(to_wire(value)))
            else:
                if type(value) is not arg.cls:
                    raise TypeError(name)
                arg.write(value, out, packer)


def _array_spec(info: Any) -> ArraySpec | None:
    """The spec of an array field: annotation ndarray, the spec its only metadata."""
    meta = info.metadata
    if info.annotation is np.ndarray and len(meta) == 1 and isinstance(meta[0], ArraySpec):
        return meta[0]
    return None


def _nested_model(info: Any) -> type[BaseModel] | None:
    tp = info.annotation
    if isinstance(tp, type) and issubclass(tp, BaseModel) and not info.metadata:
        return tp
    return None


def _plain_model(cls: type[BaseModel], *, decoding: bool) -> bool:
    """No hook that could see the raw input (decoding) or change the output (encoding)."""
    d = cls.__pydantic_decorators__
    if cls.model_config.get("extra") == "allow" or any(
        f.alias or f.validation_alias or f.serialization_alias for f in cls.model_fields.values()
    ):
        return False
    if decoding:  # after-validators see validated values only: the prevalidated arrays are those
        return not (d.validators or d.root_validators or d.model_validators
                    or any(v.info.mode != "after" for v in d.field_validators.values()))
    return not (d.field_serializers or d.model_serializers or d.computed_fields
                or any(f.exclude for f in cls.model_fields.values()))


def _has_hooks(meta: Any) -> bool:
    return hasattr(meta, "__get_pydantic_core_schema__")  # validators, serializers, ArraySpec


def _mentions_array(tp: Any, seen: frozenset[type] = frozenset()) -> bool:
    """Whether an annotation involves an array (or a model with one) anywhere inside."""
    if isinstance(tp, ArraySpec) or tp is np.ndarray:
        return True
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        if tp in seen:  # a recursive model
            return False
        inner = seen | {tp}
        return any(_mentions_array(f.annotation, inner) or any(_mentions_array(m, inner) for m in f.metadata)
                   for f in tp.model_fields.values())
    return any(_mentions_array(a, seen) for a in get_args(tp))


def _decoder_tree(cls: type[BaseModel], keys: list[str], specs: list[ArraySpec]) -> _Tree | None:
    """The arrays of ``cls`` (appending their keys and specs in _collect's order), or None."""
    if not _plain_model(cls, decoding=True):
        return None
    array_keys: list[str] = []
    nested: list[tuple[str, type[BaseModel]]] = []
    for name, info in cls.model_fields.items():
        spec = _array_spec(info)
        sub_cls = _nested_model(info)
        if spec is not None:
            array_keys.append(name)
            keys.append(name)
            specs.append(spec)
        elif sub_cls is not None:
            if _mentions_array(sub_cls):
                nested.append((name, sub_cls))
        elif _mentions_array(info.annotation) or any(map(_mentions_array, info.metadata)):
            return None  # an array somewhere the plan does not model (a list, an Optional...)
    model_keys: list[tuple[str, _Tree]] = []
    for name, sub_cls in nested:  # after this level's arrays, like _collect
        sub = _decoder_tree(sub_cls, keys, specs)
        if sub is None:
            return None
        model_keys.append((name, sub))
    return tuple(array_keys), tuple(model_keys)


#: Fewest arrays for which the batch pays (measured: break-even at two, a third faster at eight).
_MIN_BATCH = 3


def _compile_decoder(cls: type[BaseModel]) -> _Decoder | None:
    keys: list[str] = []
    specs: list[ArraySpec] = []
    tree = _decoder_tree(cls, keys, specs)
    return _Decoder(tree, tuple(keys), tuple(specs)) if tree is not None and len(specs) >= _MIN_BATCH else None


#: Scalar annotations whose values model_dump returns unchanged, by exact type.
_SCALARS: dict[Any, type] = {int: int, float: float, str: str, bool: bool, bytes: bytes, type(None): type(None)}


def _scalar_types(tp: Any) -> set[type] | None:
    """The exact types a plain scalar field holds; None if the annotation is anything else."""
    origin = get_origin(tp)
    if origin is typing.Annotated:
        base, *meta = get_args(tp)
        return None if any(map(_has_hooks, meta)) else _scalar_types(base)
    if origin is Literal:
        return {type(a) for a in get_args(tp)}
    if origin in (Union, types.UnionType):
        out: set[type] = set()
        for a in get_args(tp):
            sub = _scalar_types(a)
            if sub is None:
                return None
            out |= sub
        return out
    return {_SCALARS[tp]} if tp in _SCALARS else None


def _compile_encoder(cls: type[BaseModel], packer: msgpack.Packer,
                     seen: frozenset[type] = frozenset()) -> _Encoder | None:
    if cls in seen or not _plain_model(cls, decoding=False):
        return None
    fields: list[tuple[str, str, Any]] = []
    for name, info in cls.model_fields.items():
        spec = _array_spec(info)
        sub_cls = _nested_model(info)
        if spec is not None:
            if None in spec.shape:
                fields.append((name, _ARRAY, None))
            else:
                fields.append((name, _FIXED_ARRAY, (spec, _fixed_array_header(spec, packer))))
        elif sub_cls is not None:
            sub = _compile_encoder(sub_cls, packer, seen | {cls})
            if sub is None:
                return None
            fields.append((name, _MODEL, sub))
        else:
            allowed = _scalar_types(info.annotation)
            if allowed is None or any(map(_has_hooks, info.metadata)):
                return None  # containers, custom serializers...: model_dump
            fields.append((name, _PLAIN, frozenset(allowed)))
    return _Encoder(cls, fields, packer)


def _fixed_array_header(spec: ArraySpec, packer: msgpack.Packer) -> bytes:
    """The packed wire map of a fixed-shape array up to its raw bytes, as msgpack packs it."""
    n = spec._itemsize * math.prod(spec.shape)  # type: ignore[arg-type]
    whole = packer.pack({"dtype": _WIRE_DTYPE.get(spec.np_dtype, spec.np_dtype.str),
                         "shape": list(spec.shape), "data": bytes(n)})
    return whole[: len(whole) - n]


def _new_packer() -> msgpack.Packer:
    return msgpack.Packer(use_bin_type=True)  # what packb(..., use_bin_type=True) uses


# Plans of the known message types up front (a compiler bug fails at import, not mid-stream);
# any other model type's on first use (a race only compiles it twice).
_decoders: dict[type, _Decoder | None] = {cls: _compile_decoder(cls) for cls in MESSAGE_TYPES}
_encoders: dict[type, _Encoder | None] = {cls: _compile_encoder(cls, _new_packer()) for cls in MESSAGE_TYPES}
_local = threading.local()


def _decoder(cls: type[BaseModel]) -> _Decoder | None:
    try:
        return _decoders[cls]
    except KeyError:
        plan = _decoders[cls] = _compile_decoder(cls)
        return plan


def _encoder(cls: type[BaseModel]) -> _Encoder | None:
    try:
        return _encoders[cls]
    except KeyError:
        plan = _encoders[cls] = _compile_encoder(cls, _new_packer())
        return plan


def _packer() -> msgpack.Packer:
    """This thread's Packer: reused, since creating one costs ~0.3 µs (a Packer is not thread-safe)."""
    try:
        return _local.packer
    except AttributeError:
        packer = _local.packer = _new_packer()
        return packer
