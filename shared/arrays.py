"""numpy arrays as pydantic fields, carried on the wire as raw little-endian bytes.

Wire form of an array (a msgpack map, never a list of floats):

    {"dtype": "<f8", "shape": [27, 4, 4], "data": <bin, C order>}

A field declares what it accepts with :class:`ArraySpec`::

    T_world_wrist: Annotated[np.ndarray, ArraySpec("float64", (4, 4))]

Validation checks dtype, shape (``None`` = any length on that axis), byte count and, unless
``allow_nonfinite``, that every value is finite. Decoded arrays are read-only views of the
received bytes (no copy); copy before mutating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import PydanticCustomError, core_schema

#: Context key set by the codec: values must be in wire form, not Python conveniences.
WIRE_CONTEXT = "bunny_wire"


@dataclass(frozen=True, slots=True)
class ArraySpec:
    """Dtype and shape contract of one array field.

    ``shape`` entries are exact lengths or ``None`` (any length); ``bounds`` optionally
    restricts values to ``[low, high]`` (for integer counts such as 12-bit FSR readings);
    ``homogeneous`` requires the last row of every trailing 4x4 block to be ``0 0 0 1``.
    """

    dtype: str
    shape: tuple[int | None, ...]
    allow_nonfinite: bool = False
    bounds: tuple[float, float] | None = None
    homogeneous: bool = False
    np_dtype: np.dtype = field(init=False, repr=False, compare=False)
    _fixed_shape: list[int] | None = field(init=False, repr=False, compare=False)
    _check_finite: bool = field(init=False, repr=False, compare=False)
    _dtype_str: str = field(init=False, repr=False, compare=False)
    _fixed_axes: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Precomputed once: validation runs on every received message.
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype).newbyteorder("<"))
        fixed = None if None in self.shape else [int(n) for n in self.shape]
        object.__setattr__(self, "_fixed_shape", fixed)
        object.__setattr__(self, "_dtype_str", self.np_dtype.str)
        axes = tuple((i, n) for i, n in enumerate(self.shape) if n is not None)
        object.__setattr__(self, "_fixed_axes", axes)
        object.__setattr__(self, "_check_finite", self.np_dtype.kind == "f" and not self.allow_nonfinite)
        if self.homogeneous and self.np_dtype.str != "<f8":
            raise ValueError("homogeneous transforms are float64")
        if self.homogeneous and self.shape[-2:] != (4, 4):
            raise ValueError("homogeneous arrays end in (4, 4)")

    # -- pydantic hooks -------------------------------------------------------------------
    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.with_info_plain_validator_function(
            self._validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                to_wire, when_used="always"
            ),
        )

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        shape_items: list[dict[str, Any]] = [
            {"type": "integer", "minimum": 0} if n is None else {"const": n} for n in self.shape
        ]
        return {
            "type": "object",
            "description": (
                f"numpy array, dtype {self.np_dtype.str}, shape "
                f"({', '.join('N' if n is None else str(n) for n in self.shape)})"
                + ("" if self.allow_nonfinite else ", finite values")
                + (f", values in [{self.bounds[0]}, {self.bounds[1]}]" if self.bounds else "")
                + "; data is the raw little-endian C-order bytes"
            ),
            "properties": {
                "dtype": {"const": self.np_dtype.str},
                "shape": {
                    "type": "array",
                    "prefixItems": shape_items,
                    "minItems": len(self.shape),
                    "maxItems": len(self.shape),
                },
                "data": {"type": "string", "contentEncoding": "base64"},
            },
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
        }

    # -- validation -----------------------------------------------------------------------
    def _validate(self, value: Any, info: core_schema.ValidationInfo) -> np.ndarray:
        if type(value) is dict:
            return self._from_wire(value)
        if info.context and info.context.get(WIRE_CONTEXT):
            raise PydanticCustomError(
                "array_wire_form",
                "expected an array map {{dtype, shape, data}}, got {kind}",
                {"kind": type(value).__name__},
            )
        try:
            arr = np.asarray(value, dtype=self.np_dtype)
        except (TypeError, ValueError) as exc:
            raise PydanticCustomError(
                "array_type", "cannot convert to {dtype}: {err}",
                {"dtype": self.np_dtype.str, "err": str(exc)},
            ) from None
        self._check_shape(arr.shape)
        self._check_values(arr.ravel())
        return arr

    def _from_wire(self, value: dict[str, Any]) -> np.ndarray:
        if len(value) != 3:
            raise PydanticCustomError(
                "array_wire_form", "array map must have exactly dtype, shape, data; got {keys}",
                {"keys": sorted(map(str, value.keys()))},
            )
        try:
            dtype, shape, data = value["dtype"], value["shape"], value["data"]
        except KeyError as exc:
            raise PydanticCustomError(
                "array_wire_form", "array map lacks {key}", {"key": str(exc)}
            ) from None
        if dtype != self._dtype_str:
            raise PydanticCustomError(
                "array_dtype", "dtype must be {expected}, got {got!r}",
                {"expected": self.np_dtype.str, "got": str(dtype)[:32]},
            )
        if shape != self._fixed_shape:  # fast path for fixed shapes; the full check otherwise
            if not isinstance(shape, list) or not all(type(n) is int and n >= 0 for n in shape):
                raise PydanticCustomError(
                    "array_shape", "shape must be a list of non-negative ints, got {got}",
                    {"got": str(shape)[:64]},
                )
            self._check_shape(tuple(shape))
        if type(data) is not bytes:
            raise PydanticCustomError(
                "array_data", "data must be bytes, got {kind}", {"kind": type(data).__name__}
            )
        n_bytes = self.np_dtype.itemsize * math.prod(shape)  # Python ints: no overflow
        if len(data) != n_bytes:
            raise PydanticCustomError(
                "array_data", "shape {shape} needs {need} bytes, got {got}",
                {"shape": str(shape), "need": n_bytes, "got": len(data)},
            )
        flat = np.frombuffer(data, dtype=self.np_dtype)
        self._check_values(flat)
        return flat.reshape(shape)

    def _check_shape(self, shape: tuple[int, ...]) -> None:
        if len(shape) != len(self.shape) or any(shape[i] != n for i, n in self._fixed_axes):
            raise PydanticCustomError(
                "array_shape", "shape must be {expected}, got {got}",
                {"expected": _shape_str(self.shape), "got": _shape_str(shape)},
            )

    def _check_values(self, flat: np.ndarray) -> None:
        """Value checks on the flattened array (1-D views make the numpy calls cheapest)."""
        if self._check_finite and not np.isfinite(flat).all():
            raise PydanticCustomError(
                "array_nonfinite", "non-finite value at flat index {index}",
                {"index": _first_nonfinite(flat)},
            )
        if self.homogeneous and (
            flat[12:].tobytes() != _LAST_ROW_BYTES
            if flat.size == 16
            else flat.reshape(-1, 16)[:, 12:].tobytes() != _LAST_ROW_BYTES * (flat.size // 16)
        ):
            raise PydanticCustomError(
                "array_not_homogeneous", "last row of a 4x4 pose must be [0, 0, 0, 1]", {}
            )
        if self.bounds is not None and flat.size:
            low, high = self.bounds
            if flat.min() < low or flat.max() > high:
                raise PydanticCustomError(
                    "array_bounds", "values must lie in [{low}, {high}], got [{min}, {max}]",
                    {"low": low, "high": high, "min": flat.min().item(), "max": flat.max().item()},
                )


_LAST_ROW_BYTES = np.array([0.0, 0.0, 0.0, 1.0], dtype="<f8").tobytes()


def _first_nonfinite(flat: np.ndarray) -> str:
    return str(int(np.flatnonzero(~np.isfinite(flat))[0]))


def to_wire(arr: np.ndarray) -> dict[str, Any]:
    """The wire map of an array: little-endian dtype string, shape, raw C-order bytes."""
    dtype_str = _WIRE_DTYPE.get(arr.dtype)
    if dtype_str is None:  # big-endian or unusual dtype: convert once, then cache its name
        arr = arr.astype(arr.dtype.newbyteorder("<"))
        dtype_str = arr.dtype.str
    return {"dtype": dtype_str, "shape": list(arr.shape), "data": arr.tobytes()}  # C order


# dtype.str costs ~0.3 µs per call; encoding runs it for every array of every message.
_WIRE_DTYPE = {
    np.dtype(name): np.dtype(name).str
    for name in ("<f8", "<f4", "<u2", "|u1", "<i8", "<i4", "<u4", "<i2", "|i1", "|b1")
}


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
