"""A small declarative schema for the TOML files of a capture folder (``docs/capture-format.md``).

A file's layout is a frozen dataclass: each field's type says what the TOML value must be
(``float``, ``int``, ``str``, ``bool``, a fixed-length ``tuple[float, float]``, a nested
dataclass for a ``[table]``, ``tuple[D, ...]`` of a dataclass ``D`` for an ``[[array]]`` of
tables) and :func:`setting` adds its range or choices. :func:`read_dataclass` checks a parsed
table against it and builds the dataclass; every error names the file and the field::

    rig.toml: field 'camera.codec': expected one of 'mjpeg', 'h264', 'hevc', got 'vp9'

A dataclass may define ``_validate(self, fail)`` for checks across its fields; it calls
``fail(field, expected, got)`` (the field relative to the dataclass's table) to refuse.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Lamp:
...     power_w: float = setting(5.0, lo=0, hi=100, lo_open=True)
...     colour: str = setting("white", choices=("white", "amber"))
>>> read_dataclass(Lamp, {"power_w": 12}, source="lamp.toml")
Lamp(power_w=12.0, colour='white')
>>> read_dataclass(Lamp, {"colour": "blue"}, source="lamp.toml")
Traceback (most recent call last):
...
btfscan._errors.BtfscanError: lamp.toml: field 'colour': expected one of 'white', 'amber', got 'blue'
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

from btfscan._errors import BtfscanError

MISSING: Any = object()


def setting(default: Any = MISSING, *, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False,
            choices: tuple[str, ...] | None = None, default_factory: Any = MISSING) -> Any:
    """A dataclass field with the range ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``) of a number or
    of each element of a tuple, or the ``choices`` of a string. No default: the field is required."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if default is MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class TableReader:
    """Typed access to one TOML table that names the offending field in every error."""

    def __init__(self, table: Any, where: str, source: str):
        if not isinstance(table, dict):
            raise BtfscanError(f"{source}: {where}: expected a table, got {type(table).__name__}")
        self.t, self.where, self.source = table, where, source
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def err(self, key: str, expected: str, got: Any = MISSING) -> BtfscanError:
        tail = "missing" if got is MISSING else f"got {got!r}"
        return BtfscanError(f"{self.source}: field '{self.name(key)}': expected {expected}, {tail}")

    def raw(self, key: str, default: Any, expected: str) -> Any:
        self.used.add(key)
        if key not in self.t:
            if default is MISSING:
                raise self.err(key, expected)
            return default
        return self.t[key]

    def number(self, key: str, default: Any = MISSING, *, lo: float = -math.inf, hi: float = math.inf,
               lo_open: bool = False, integer: bool = False) -> float:
        kind = "an integer" if integer else "a number"
        rng = f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]" if (lo > -math.inf or hi < math.inf) else ""
        v = self.raw(key, default, kind + rng)
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
            raise self.err(key, kind + rng, v)
        if v < lo or v > hi or (lo_open and v == lo):
            raise self.err(key, kind + rng, v)
        return int(v) if integer else float(v)

    def string(self, key: str, default: Any = MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        """A string; a required one without ``choices`` must not be empty."""
        expected = f"one of {', '.join(repr(c) for c in choices)}" if choices else "a string"
        v = self.raw(key, default, expected)
        if not isinstance(v, str) or (choices and v not in choices) or (not choices and not v and default is MISSING):
            raise self.err(key, expected, v)
        return v

    def boolean(self, key: str, default: Any = MISSING) -> bool:
        v = self.raw(key, default, "true or false")
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v

    def vector(self, key: str, n: int, default: Any = MISSING, *, integer: bool = False,
               lo: float = -math.inf, hi: float = math.inf) -> tuple:
        kind = "integers" if integer else "numbers"
        rng = f" in [{lo:g}, {hi:g}]" if (lo > -math.inf or hi < math.inf) else ""
        expected = f"a list of {n} {kind}{rng}"
        v = self.raw(key, default, expected)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(key, expected, v)
        out = []
        for x in v:
            good = isinstance(x, int) if integer else isinstance(x, (int, float))
            if isinstance(x, bool) or not good or not (lo <= x <= hi) or (not integer and not math.isfinite(x)):
                raise self.err(key, expected, v)
            out.append(int(x) if integer else float(x))
        return tuple(out)

    def table(self, key: str, required: bool = False) -> TableReader:
        self.used.add(key)
        if key not in self.t:
            if required:
                raise self.err(key, "a table")
            return TableReader({}, self.name(key), self.source)
        return TableReader(self.t[key], self.name(key), self.source)

    def tables(self, key: str) -> list[TableReader]:
        """A required, non-empty ``[[key]]`` array of tables."""
        v = self.raw(key, MISSING, f"an array of [[{key}]] tables")
        if not isinstance(v, list) or not v:
            raise self.err(key, f"a non-empty array of [[{key}]] tables", v)
        return [TableReader(t, f"{self.name(key)}[{k}]", self.source) for k, t in enumerate(v)]

    def finish(self) -> None:
        extra = sorted(set(self.t) - self.used)
        if extra:
            raise BtfscanError(f"{self.source}: field '{self.name(extra[0])}': unknown field "
                               f"(expected one of {', '.join(sorted(self.used))})")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return MISSING


def _read_value(r: TableReader, key: str, tp: Any, default: Any, meta: Any) -> Any:
    lo, hi = meta.get("lo", -math.inf), meta.get("hi", math.inf)
    if dataclasses.is_dataclass(tp):
        return _read_into(tp, r.table(key))
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
        return tuple(_read_into(args[0], t) for t in r.tables(key))
    if origin is tuple and args and all(a in (int, float) for a in args):
        return r.vector(key, len(args), default, integer=args[0] is int, lo=lo, hi=hi)
    if tp is bool:
        return r.boolean(key, default)
    if tp is int or tp is float:
        return r.number(key, default, lo=lo, hi=hi, lo_open=meta.get("lo_open", False), integer=tp is int)
    if tp is str:
        return r.string(key, default, choices=meta.get("choices"))
    raise TypeError(f"schema: field {key!r} has a type the schema cannot read: {tp!r}")


def _read_into(cls: type, r: TableReader, *, skip: tuple[str, ...] = ()) -> Any:
    """Read every field of ``cls`` from ``r`` (in field order), refuse unknown keys, run ``_validate``."""
    hints = typing.get_type_hints(cls)
    values = {f.name: _read_value(r, f.name, hints[f.name], _default(f), f.metadata)
              for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    r.finish()
    obj = cls(**values)
    check = getattr(obj, "_validate", None)
    if check is not None:
        def fail(field: str, expected: str, got: Any = MISSING) -> typing.NoReturn:
            raise r.err(field, expected, got)

        check(fail)
    return obj


def read_dataclass(cls: type, table: Any, *, source: str, where: str = "",
                   reader: TableReader | None = None) -> Any:
    """Check the parsed TOML ``table`` against dataclass ``cls`` and build it.

    ``source`` names the file in errors; ``where`` the table's own field path. ``reader``: a
    :class:`TableReader` of ``table`` whose other keys the caller has already read (they
    count as known).
    """
    return _read_into(cls, reader if reader is not None else TableReader(table, where, source))


def to_toml(obj: Any) -> Any:
    """A dataclass as plain TOML values (tables, lists, scalars), fields in order."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_toml(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_toml(v) for v in obj]
    return obj
