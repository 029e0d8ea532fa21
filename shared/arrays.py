"""numpy arrays as pydantic fields, carried on the wire as raw little-endian bytes.

Wire form of an array (a msgpack map, never a list of floats):

    {"dtype": "<f8", "shape": [27, 4, 4], "data": <bin, C order>}

A field declares what it accepts with :class:`ArraySpec`::

    T_world_wrist: Annotated[np.ndarray, ArraySpec("float64", (4, 4))]

Validation checks dtype, shape (``None`` = any length on that axis), byte count and, unless
``allow_nonfinite``, that every value is finite. Decoded arrays are read-only views of the
received bytes (no copy); copy before mutating.

The codec's fast path (:mod:`bunny.codec_fast`) checks the values of all arrays of a message in
one go with :class:`WireBatch` (the same checks, one numpy call per kind of check for all of
them); the per-field validator below stays the reference, and names the failing field whenever
the batch finds a problem.
"""

from __future__ import annotations

import math
import operator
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

    ``shape`` entries are exact lengths, tuples of the lengths allowed (``(25, 27)``) or ``None``
    (any length); ``bounds`` optionally
    restricts values to ``[low, high]`` (for integer counts such as 12-bit FSR readings);
    ``homogeneous`` requires the last row of every trailing 4x4 block to be ``0 0 0 1``.
    """

    dtype: str
    shape: tuple[int | tuple[int, ...] | None, ...]
    allow_nonfinite: bool = False
    bounds: tuple[float, float] | None = None
    homogeneous: bool = False
    np_dtype: np.dtype = field(init=False, repr=False, compare=False)
    _fixed_shape: list[int] | None = field(init=False, repr=False, compare=False)
    _check_finite: bool = field(init=False, repr=False, compare=False)
    _dtype_str: str = field(init=False, repr=False, compare=False)
    _fixed_axes: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)
    _itemsize: int = field(init=False, repr=False, compare=False)
    _fixed_of: Any = field(init=False, repr=False, compare=False, default=None)
    _fixed_values: Any = field(init=False, repr=False, compare=False, default=None)
    _choice_axes: tuple[tuple[int, frozenset[int]], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Precomputed once: validation runs on every received message.
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype).newbyteorder("<"))
        ints = [n for n in self.shape if isinstance(n, int)]
        fixed = ints if len(ints) == len(self.shape) else None
        object.__setattr__(self, "_fixed_shape", fixed)
        object.__setattr__(self, "_dtype_str", self.np_dtype.str)
        axes = tuple((i, n) for i, n in enumerate(self.shape) if type(n) is int)
        choices = tuple((i, frozenset(n)) for i, n in enumerate(self.shape) if isinstance(n, tuple))
        object.__setattr__(self, "_choice_axes", choices)
        object.__setattr__(self, "_fixed_axes", axes)
        # itemgetter: the fixed axes of a shape in one C call (a generator costs ~0.5 µs).
        if axes:
            object.__setattr__(self, "_fixed_of", operator.itemgetter(*(i for i, _ in axes)))
            values = tuple(n for _, n in axes)
            object.__setattr__(self, "_fixed_values", values if len(values) > 1 else values[0])
        object.__setattr__(self, "_check_finite", self.np_dtype.kind == "f" and not self.allow_nonfinite)
        object.__setattr__(self, "_itemsize", self.np_dtype.itemsize)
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
            {"type": "integer", "minimum": 0} if n is None else {"enum": list(n)} if isinstance(n, tuple)
            else {"const": n} for n in self.shape
        ]
        return {
            "type": "object",
            "description": (
                f"numpy array, dtype {self.np_dtype.str}, shape {_shape_str(self.shape)}"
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
        context = info.context
        if context and context.get(WIRE_CONTEXT):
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
        shape, data = self._wire_parts(value)
        flat = np.frombuffer(data, dtype=self.np_dtype)
        self._check_values(flat)
        return flat.reshape(shape)

    def _wire_parts(self, value: dict[str, Any]) -> tuple[list[int], bytes]:
        """Shape and data of a wire map after the structural checks (keys, dtype, shape, byte count)."""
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
            if not isinstance(shape, list) or not _non_negative_ints(shape):
                raise PydanticCustomError(
                    "array_shape", "shape must be a list of non-negative ints, got {got}",
                    {"got": str(shape)[:64]},
                )
            self._check_shape(shape)
        if type(data) is not bytes:
            raise PydanticCustomError(
                "array_data", "data must be bytes, got {kind}", {"kind": type(data).__name__}
            )
        n_bytes = self._itemsize * math.prod(shape)  # Python ints: no overflow
        if len(data) != n_bytes:
            raise PydanticCustomError(
                "array_data", "shape {shape} needs {need} bytes, got {got}",
                {"shape": str(shape), "need": n_bytes, "got": len(data)},
            )
        return shape, data

    def _check_shape(self, shape: tuple[int, ...] | list[int]) -> None:
        if len(shape) != len(self.shape) or (
            self._fixed_axes and self._fixed_of(shape) != self._fixed_values
        ) or any(shape[i] not in allowed for i, allowed in self._choice_axes):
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
        if not self._in_bounds(flat):
            low, high = self.bounds  # type: ignore[misc]
            raise PydanticCustomError(
                "array_bounds", "values must lie in [{low}, {high}], got [{min}, {max}]",
                {"low": low, "high": high, "min": flat.min().item(), "max": flat.max().item()},
            )

    def _in_bounds(self, arr: np.ndarray) -> bool:
        if self.bounds is None or not arr.size:
            return True
        low, high = self.bounds
        return not (arr.min() < low or arr.max() > high)


_LAST_ROW_BYTES = np.array([0.0, 0.0, 0.0, 1.0], dtype="<f8").tobytes()
_F8 = np.dtype("<f8")
_POSE_BYTES = np.dtype([("rows_0_to_2", "V96"), ("last_row", "V32")])  # one 4x4 float64 pose


class WireBatch:
    """Checks the values of the arrays of one message layout (a fixed list of specs) in one go.

    :meth:`values_ok` makes the value checks of each spec's field validator (the structural ones,
    dtype, shape and byte count, are the caller's), but once for all arrays: numpy's ~1 µs per
    call, not the data, is what small arrays cost, and a two-hand frame has eight. Finiteness is
    checked on the joined bytes of all arrays of a dtype, the homogeneous last rows on the joined
    bytes of all pose arrays.
    """

    def __init__(self, specs: tuple[ArraySpec, ...]) -> None:
        self.specs = specs
        finite: dict[np.dtype, list[int]] = {}
        for i, spec in enumerate(specs):
            if spec._check_finite:
                finite.setdefault(spec.np_dtype, []).append(i)
        # Indices of the arrays each check covers.
        self._finite = [(dtype, tuple(ix)) for dtype, ix in finite.items()]
        self._poses = tuple(i for i, spec in enumerate(specs) if spec.homogeneous)
        self._bounded = tuple(i for i, spec in enumerate(specs) if spec.bounds is not None)

    def values_ok(self, arrays: list[np.ndarray], datas: list[bytes]) -> bool:
        """The value checks (finite, homogeneous, bounds) of arrays already built from ``datas``
        (one per spec, structure checked)."""
        joined: dict[tuple[int, ...], bytes] = {}  # the poses are often all the finite arrays
        for dtype, ix in self._finite:
            buf = joined[ix] = _join(datas, ix)
            # tobytes + find: ``.all()`` alone costs more than isfinite on a few kB.
            if b"\0" in np.isfinite(np.frombuffer(buf, dtype)).tobytes():
                return False
        if self._poses:
            buf = joined.get(self._poses) or _join(datas, self._poses)
            # Pose arrays are whole C-order 4x4 blocks of 128 bytes, the last row their last 32;
            # compared as bytes, like the field check (so -0.0 fails there and here).
            last_rows = np.frombuffer(buf, _POSE_BYTES)["last_row"]
            if last_rows.tobytes() != _LAST_ROW_BYTES * len(last_rows):
                return False
        for i in self._bounded:
            if not self.specs[i]._in_bounds(arrays[i]):
                return False
        return True


def _join(datas: list[bytes], ix: tuple[int, ...]) -> bytes:
    return b"".join(datas if len(ix) == len(datas) else [datas[i] for i in ix])


def _non_negative_ints(shape: list[Any]) -> bool:
    for n in shape:  # a plain loop: 3x faster than all() over a generator
        if type(n) is not int or n < 0:
            return False
    return True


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


def _shape_str(shape: tuple[int | tuple[int, ...] | None, ...] | list[int]) -> str:
    return "(" + ", ".join("N" if n is None else "|".join(map(str, n)) if isinstance(n, tuple) else str(n)
                           for n in shape) + ")"


def clip(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """``np.clip`` (``minimum(maximum(x, lo), hi)``, NaN stays NaN) at half its cost on a joint
    vector: np.clip's dispatch takes ~4.5 µs on 7 values, the two ufuncs ~2.4. For the hot loops
    (a control tick clips a dozen vectors)."""
    return np.minimum(np.maximum(x, lo), hi)
