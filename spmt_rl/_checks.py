"""Argument checks shared by the package (goal specs, environments, the agent): each returns the accepted
value or raises ``TypeError`` (a value of the wrong kind) or ``ValueError`` (the right kind, out of range),
naming the argument, showing the value and saying what is accepted."""

from __future__ import annotations

import math
import reprlib
from collections.abc import Mapping
from typing import Any

import numpy as np


def contains_bool(value) -> bool:
    """Whether ``value`` is a bool or a (nested) list/tuple holding one (numpy would turn it into 1.0)."""
    return isinstance(value, bool | np.bool_) or (
        isinstance(value, list | tuple) and any(contains_bool(v) for v in value)
    )


def kind(value, arr: np.ndarray) -> str:
    """What a rejected non-real value is, for a message: a bool or its dtype."""
    return "booleans are not numbers here" if contains_bool(value) or arr.dtype.kind == "b" else f"dtype {arr.dtype}"


def real(name: str, value, accepted: str, ok=lambda v: True):
    """Return ``value`` if it is a real number (not a bool) that is finite and satisfies ``ok``.

    A 0-d numeric array counts as its number.
    """
    v = value.item() if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf" else value
    if isinstance(v, bool | np.bool_) or not isinstance(v, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be {accepted}, got {reprlib.repr(value)} of type {type(value).__name__}")
    try:
        finite = math.isfinite(v)
    except OverflowError:  # an int beyond the float range
        finite = False
    if not (finite and ok(v)):
        raise ValueError(f"{name} must be {accepted}, got {reprlib.repr(value)}")
    return value


def real_array(name: str, value, accepted: str, shape_ok=lambda shape: True) -> np.ndarray:
    """``value`` as a new float64 array if it holds real numbers (not bools), of a shape that passes
    ``shape_ok``, all finite.

    ``TypeError`` for bools, strings, complex numbers and other objects; ``ValueError`` for a ragged
    nesting, a shape ``shape_ok`` refuses, or NaN/inf (the message names the first such element).
    ``accepted`` says what is wanted, shape included (e.g. ``"4 real numbers, shape (4,)"``).
    """
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError):  # e.g. a ragged nested list
        raise ValueError(f"{name} must be {accepted}, got {reprlib.repr(value)}") from None
    if raw.dtype.kind not in "iuf" or contains_bool(value):
        raise TypeError(f"{name} must be {accepted}, got {reprlib.repr(value)} ({kind(value, raw)})")
    if not shape_ok(raw.shape):
        raise ValueError(f"{name} must be {accepted}, got shape {raw.shape}")
    arr = np.array(raw, dtype=np.float64)  # a copy: the caller's array may change
    finite = np.isfinite(arr)
    if not finite.all():
        first = tuple(int(i) for i in np.unravel_index(np.argmin(finite), arr.shape))  # () for a scalar
        where = f"[{', '.join(map(str, first))}]" if first else ""
        raise ValueError(f"{name} must be {accepted}, all finite; {name}{where} is {arr[first]}")
    return arr


def count(name: str, value, accepted: str, ok=lambda v: True) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) satisfying ``ok``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be {accepted}, got {reprlib.repr(value)} of type {type(value).__name__}")
    if not ok(value):
        raise ValueError(f"{name} must be {accepted}, got {value!r}")
    return int(value)


def flag(name: str, value) -> bool:
    """A switch: ``True`` or ``False`` (a numpy bool too)."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {reprlib.repr(value)} of type {type(value).__name__}")
    return bool(value)


def choice(name: str, value, choices, allow_none: bool = False) -> None:
    """``value`` must be one of the strings ``choices`` (or ``None`` where allowed)."""
    if value is None and allow_none:
        return
    accepted = f"one of {list(choices)}" + (" or None" if allow_none else "")
    if not isinstance(value, str):
        raise TypeError(f"{name} must be {accepted}, got {reprlib.repr(value)}")
    if value not in choices:
        raise ValueError(f"{name} must be {accepted}, got {value!r}")


def seed(value, name: str = "seed") -> int | None:
    """A reset seed: ``None`` or an integer >= 0 (numpy integers are accepted and made ``int``)."""
    if value is None:
        return None
    return count(name, value, "None or an integer >= 0", lambda v: v >= 0)


def options(value, known: tuple[str, ...]) -> dict[str, Any]:
    """Reset options: ``None`` or a mapping whose keys are all in ``known``; returned as a dict."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise TypeError(f"options must be a dict with keys from {list(known)} or None, got {reprlib.repr(value)}")
    unknown = sorted((k for k in value if k not in known), key=repr)
    if unknown:
        raise ValueError(f"options: unknown reset option(s) {unknown}; known: {list(known)}")
    return dict(value)
