"""Sweep axes: a config key path and its values, parsed like ``--set`` values (``KEY=V1,V2,...``).

Also :class:`SweepError`, the error of every bad sweep (the lowest layer of :mod:`isps_torch.experiment.sweep`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..config import ConfigError, parse_overrides

__all__ = ["Axis", "SweepError", "parse_axis"]

#: Keys a sweep sets itself for every run; an axis on them is refused.
_RESERVED = {
    "name": "the sweep names each run",
    "output.dir": "runs go into the sweep folder (--out)",
    "threads": "every run gets --threads, which sweep.json records; give --threads instead",
}
_RESERVED_PREFIX = ("output.dir",)


class SweepError(ConfigError):
    """A bad sweep (axes, folder, backend, workers): nothing has run. The CLI exits with status 2."""


@dataclass(frozen=True)
class Axis:
    """One sweep axis: a config key path and its values (parsed as ``--set`` values are, i.e. YAML).

    Attributes:
        key: the dotted config key path, e.g. ``data.samples``.
        values: the parsed values, in order.
        texts: each value as a ``--set`` value text (what ``key=text`` sets).
    """

    key: str
    values: tuple[Any, ...]
    texts: tuple[str, ...]

    @property
    def numeric(self) -> bool:
        """Whether every value is a number (not a bool): the axis then gets a figure."""
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)

    def to_dict(self) -> dict:
        return {"key": self.key, "values": list(self.values), "texts": list(self.texts)}


def _split_top_level(text: str) -> list[str]:
    """Split on commas that are outside ``[]``/``{}`` and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return parts


def parse_axis(spec: str) -> Axis:
    """``"KEY=V1,V2,..."`` → :class:`Axis` (values parsed like ``--set`` values).

    Args:
        spec: ``KEY=V1,V2,...``.

    Returns:
        The :class:`Axis`.

    Raises:
        SweepError: no ``=``, a bad key, an empty axis or an empty value, a value that is not YAML, brackets
            that do not close, a repeated value; the message names the axis.
    """
    if "=" not in spec:
        raise SweepError(f"--axis expects KEY=V1,V2,..., got {spec!r}")
    key, raw = spec.split("=", 1)
    key = key.strip()
    if not raw.strip():
        raise SweepError(f"--axis {key}: the axis is empty (give at least one value: {key}=V1,V2,...)")
    texts = [t.strip() for t in _split_top_level(raw)]
    if any(not t for t in texts):
        raise SweepError(f"--axis {key}: an empty value in {raw!r} (values are separated by ',')")
    values = []
    for t in texts:
        try:
            ((k, v),) = parse_overrides([f"{key}={t}"])
        except ConfigError as exc:
            raise SweepError(f"--axis {key}: {exc}") from None
        values.append(v)
    return _make_axis(key, values, texts)


def _make_axis(key: str, values: Sequence[Any], texts: Sequence[str]) -> Axis:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*", key):
        raise SweepError(f"--axis: bad key {key!r} (a dotted config key path such as data.samples)")
    if key in _RESERVED or key.startswith(tuple(p + "." for p in _RESERVED_PREFIX)) or key == "output":
        raise SweepError(f"--axis {key}: this key cannot be swept ({_RESERVED.get(key, 'set by the sweep')})")
    if not values:
        raise SweepError(f"--axis {key}: the axis is empty (give at least one value)")
    seen = []
    for v in values:
        if any(v == s and type(v) is type(s) for s in seen):
            raise SweepError(f"--axis {key}: the value {v!r} appears twice")
        seen.append(v)
    return Axis(key=key, values=tuple(values), texts=tuple(texts))


def _as_axes(axes: Sequence[str | Axis] | Mapping[str, Sequence[Any]]) -> list[Axis]:
    if isinstance(axes, Mapping):
        out = []
        for key, vals in axes.items():
            if isinstance(vals, (str, bytes)) or not isinstance(vals, Sequence):
                raise SweepError(f"axis {key}: give a list of values, got {vals!r}")
            out.append(_make_axis(key, list(vals), [json.dumps(v) for v in vals]))
    else:
        out = [a if isinstance(a, Axis) else parse_axis(a) for a in axes]
    keys = [a.key for a in out]
    for i, a in enumerate(keys):
        for b in keys[:i]:
            if a == b:
                raise SweepError(f"--axis {a}: given twice (put all its values in one axis)")
            if a.startswith(b + ".") or b.startswith(a + "."):
                raise SweepError(f"--axis {a} and --axis {b} overlap (one is inside the other)")
    return out
