"""Small helpers shared by the config dataclasses (validation, construction from JSON dicts)."""

from __future__ import annotations

import dataclasses
from typing import Any


def check(ok: bool, key: str, expected: str, got) -> None:
    """``ValueError("{key} must be {expected}, got {got!r}")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{key} must be {expected}, got {got!r}")


def int_tuple(v: Any, n: int | None, name: str) -> tuple[int, ...]:
    """``v`` as a tuple of ``n`` ints (any length when ``n`` is None); ``ValueError`` naming ``name`` otherwise."""
    try:
        t = tuple(int(i) for i in v)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a sequence of ints, got {v!r}") from e
    if n is not None and len(t) != n:
        raise ValueError(f"{name} must have {n} entries, got {t}")
    return t


def from_fields(klass, d: dict, where: str):
    """``klass(**d)`` for a frozen config dataclass, JSON lists turned into tuples; unknown keys name ``where``."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} config must be a mapping, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(klass)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {where} config keys: {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    return klass(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
