"""Hypothesis strategies for every message, derived from the models' own field constraints."""

from __future__ import annotations

import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

import annotated_types as at
import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel

from bunny.arrays import ArraySpec


def _array(spec: ArraySpec, name: str) -> st.SearchStrategy[np.ndarray]:
    # Free axes take small lengths; an axis with a choice of lengths takes one of them.
    shape = st.tuples(*(st.integers(0, 12) if n is None else st.sampled_from(n) if isinstance(n, tuple)
                        else st.just(n) for n in spec.shape))
    dtype = spec.np_dtype
    if dtype.kind == "f":
        elements = st.floats(-1e6, 1e6, allow_nan=False, width=dtype.itemsize * 8)
    else:
        low, high = spec.bounds or (np.iinfo(dtype).min, np.iinfo(dtype).max)
        elements = st.integers(int(low), int(high))

    def build(s: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
        arr = hnp.arrays(dtype, s, elements=elements)
        if spec.homogeneous:
            def fix(a: np.ndarray) -> np.ndarray:
                a[..., 3, :] = [0.0, 0.0, 0.0, 1.0]
                return a
            arr = arr.map(fix)
        return arr

    return shape.flatmap(build)


def _scalar(tp: Any, meta: list[Any], name: str) -> st.SearchStrategy[Any]:
    origin = get_origin(tp)
    if origin is typing.Annotated:
        base, *extra = get_args(tp)
        return _scalar(base, [*meta, *extra], name)
    for m in meta:
        if isinstance(m, ArraySpec):
            return _array(m, name)
    if origin is Literal:
        return st.sampled_from(get_args(tp))
    if origin in (Union, types.UnionType):
        return st.one_of(*(_scalar(a, meta, name) for a in get_args(tp)))
    if tp is type(None):
        return st.none()
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return model_strategy(tp)
    if origin is dict:
        k, v = get_args(tp)
        return st.dictionaries(_scalar(k, [], name), _scalar(v, [], name), max_size=4)
    if origin is list:
        (item,) = get_args(tp)
        return st.lists(_scalar(item, [], name), max_size=4)
    bounds = _bounds(meta)
    if tp is bool:
        return st.booleans()
    if tp is int:
        lo = bounds.get("ge", bounds.get("gt", -(2**63) - 1) + 1)
        hi = bounds.get("le", bounds.get("lt", 2**63) - 1)
        return st.integers(int(lo), int(hi))
    if tp is float:
        return st.floats(
            min_value=bounds.get("ge", bounds.get("gt", -1e9)), max_value=bounds.get("le", bounds.get("lt", 1e9)),
            exclude_min="gt" in bounds, exclude_max="lt" in bounds, allow_nan=False, allow_infinity=False)
    if tp is str:
        return st.text(min_size=bounds.get("min_length", 0), max_size=min(bounds.get("max_length", 64), 64))
    if tp is bytes:
        return st.binary(max_size=256)
    raise NotImplementedError(f"no strategy for {name}: {tp}")


def _bounds(meta: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in meta:
        for attr in ("ge", "gt", "le", "lt", "min_length", "max_length"):
            if isinstance(m, getattr(at, attr.title().replace("_", ""), ())) or hasattr(m, attr):
                value = getattr(m, attr, None)
                if value is not None:
                    out[attr] = value
        if hasattr(m, "metadata"):  # pydantic FieldInfo inside Annotated
            out.update(_bounds(list(m.metadata)))
    return out


def model_strategy(cls: type[BaseModel]) -> st.SearchStrategy[BaseModel]:
    kwargs = {}
    for name, info in cls.model_fields.items():
        kwargs[name] = _scalar(info.annotation, list(info.metadata), name)
    return st.fixed_dictionaries(kwargs).map(lambda kw: cls(**kw))


def examples(strategy: st.SearchStrategy[Any], n: int) -> list[Any]:
    """``n`` deterministic draws of a strategy (same values every run, unlike ``.example()``)."""
    from hypothesis import HealthCheck, Phase, given, settings

    out: list[Any] = []

    @settings(max_examples=n, derandomize=True, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), deadline=None)
    @given(strategy)
    def collect(value: Any) -> None:
        out.append(value)

    collect()
    return out[:n]
