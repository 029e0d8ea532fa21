"""The JSON form of every bus message: what the recorder writes (Foxglove decodes JSON, not msgpack)
and what every reader of a recording (replay, export) decodes.

The wire form keeps numpy arrays as ``{dtype, shape, data}`` maps of raw bytes; Foxglove could
neither plot nor index those. The JSON form writes every array as nested lists of numbers
(``fsr_counts: [12, 0, ...]`` plots as ``/bunny/robot/left/tactile.fsr_counts[0]``) and ``bytes``
as base64 strings. Its JSON Schema is derived from the message model: the model's schema with
each array map replaced by a nested-array schema of the array's dtype and shape, ``$ref``s
inlined (Foxglove reads flat schemas best).

The form is lossless: dtypes and shapes are fixed by the model, floats are written with the
shortest repr that round-trips, and integers are exact, so ``from_json(cls, to_json(msg))``
re-encodes to the very same msgpack bytes (tested). That is why no raw msgpack channel is needed.
"""

from __future__ import annotations

import base64
import copy
import json
from functools import cache
from typing import Any, TypeVar

import msgspec
import numpy as np
from pydantic import BaseModel

from bunny.messages import Message
from bunny.schemagen import json_schema

M = TypeVar("M", bound=Message)


def to_obj(value: Any) -> Any:
    """A message (or any field value) as plain JSON data."""
    if isinstance(value, BaseModel):
        return {name: to_obj(getattr(value, name)) for name in type(value).model_fields}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii")
    if isinstance(value, dict):
        return {k: to_obj(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_obj(v) for v in value]
    return value


def _enc_hook(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return {name: getattr(value, name) for name in type(value).model_fields}
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"no JSON form for {type(value).__name__}")


# msgspec writes the same JSON as json.dumps(to_obj(msg)) (floats as their shortest round-trip
# repr, bytes as base64) ~6x faster: the recorder writes every message of the system so. It
# would write a NaN as null, but no message holds one: the models refuse non-finite floats and
# arrays.
#: The MCAP profile of an episode file: messages in this JSON form on channels ``/<key>``.
MCAP_PROFILE = "bunny"

_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)


def to_json(msg: Message) -> bytes:
    return _ENCODER.encode(msg)


def from_obj(cls: type[M], obj: dict[str, Any]) -> M:
    """Rebuild the message from its JSON form (validated by the model, as from the wire)."""
    return cls.model_validate(_decode_bytes(cls, obj))


def from_json(cls: type[M], data: bytes | str) -> M:
    return from_obj(cls, json.loads(data))


def _decode_bytes(cls: type[BaseModel], obj: dict[str, Any]) -> dict[str, Any]:
    out = dict(obj)
    for name, field in cls.model_fields.items():
        if name in out and field.annotation is bytes and isinstance(out[name], str):
            out[name] = base64.b64decode(out[name])
    return out


# --------------------------------------------------------------------------- schemas
_NUMBER_KIND = {"f": {"type": "number"}, "b": {"type": "boolean"}}


def _array_schema(dtype: str, dims: list[int | tuple[int, ...] | None], description: str) -> dict[str, Any]:
    kind = np.dtype(dtype).kind
    if kind in "iu":
        info = np.iinfo(np.dtype(dtype))
        node: dict[str, Any] = {"type": "integer", "minimum": int(info.min), "maximum": int(info.max)}
    else:
        node = dict(_NUMBER_KIND[kind])
    for n in reversed(dims):
        node = {"type": "array", "items": node}
        if isinstance(n, tuple):  # one of several lengths
            node["minItems"], node["maxItems"] = min(n), max(n)
        elif n is not None:
            node["minItems"] = node["maxItems"] = n
    node["description"] = description.replace("; data is the raw little-endian C-order bytes",
                                              "; nested lists of numbers (JSON form)")
    return node


def _is_array_map(node: dict[str, Any]) -> bool:
    props = node.get("properties")
    return (node.get("type") == "object" and isinstance(props, dict)
            and set(props) == {"dtype", "shape", "data"} and "const" in props["dtype"])


def _rewrite(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, list):
        return [_rewrite(n, defs) for n in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        target = defs[node["$ref"].rsplit("/", 1)[-1]]
        merged = {**target, **{k: v for k, v in node.items() if k != "$ref"}}
        return _rewrite(merged, defs)
    if _is_array_map(node):
        dims = [item.get("const", tuple(item["enum"]) if "enum" in item else None)
                for item in node["properties"]["shape"]["prefixItems"]]
        return _array_schema(node["properties"]["dtype"]["const"], dims, node.get("description", ""))
    if node.get("type") == "string" and node.get("format") == "binary":
        out = {k: v for k, v in node.items() if k != "format"}
        if "maxLength" in out:  # the limit is on the bytes; base64 takes 4 characters per 3
            out["maxLength"] = -(-out["maxLength"] // 3) * 4
        return {**out, "contentEncoding": "base64"}
    return {k: _rewrite(v, defs) for k, v in node.items()}


@cache
def _schema(cls: type[Message]) -> str:
    base = copy.deepcopy(json_schema(cls))
    defs = base.pop("$defs", {})
    schema = _rewrite(base, defs)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["x-bunny-envelope"] = ("JSON form: arrays as nested lists, bytes as base64 "
                                  "(see bunny_services.recorder.jsonform)")
    return json.dumps(schema, sort_keys=True)


def json_form_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema of the JSON form of ``cls`` (draft 2020-12, no ``$ref``)."""
    return json.loads(_schema(cls))


def json_form_schema_bytes(cls: type[Message]) -> bytes:
    return _schema(cls).encode()
