"""The one codec of bunny-teleop: typed messages <-> msgpack bytes.

Payload layout (msgpack): ``[schema_name, major, minor, body]`` where ``body`` is the map of the
message's fields and arrays are ``{dtype, shape, data}`` maps (see :mod:`bunny.arrays`).

Every decode failure, whatever its cause (truncated bytes, wrong types or shapes, NaN, unknown
schema or major version), raises :class:`DecodeError`, which names the message type, the field
and the problem. Nothing else escapes :func:`decode`.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from bunny.arrays import WIRE_CONTEXT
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
    major, minor = cls.VERSION
    return msgpack.packb([cls.SCHEMA, major, minor, msg.model_dump()], use_bin_type=True)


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
    try:
        return cls.model_validate(body, strict=True, context=_WIRE)  # type: ignore[return-value]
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
