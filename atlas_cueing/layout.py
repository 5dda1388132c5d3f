"""One table per layout: offsets of flat vectors and wire messages, checked when built.

A :class:`Layout` is an ordered table of fields (name, element count, type, unit, doc).
From it come the offset of each field, slices, total size, the element names used as CSV
column names (``"v"`` + ``"xyz"`` -> ``vx, vy, vz``) and, for wire messages, the ``struct``
format and byte offsets. Building a layout checks it (:class:`LayoutError` at import
time): no two fields overlap, names are unique, and every group of fields claimed
contiguous is contiguous, in order, with nothing between.

The compiled tick indexes flat float64 arrays with module-level constants, e.g.
``F_POS, F_VEL = FILTERS.offsets("pos", "vel")``: the values are plain ``int`` s, so numba
freezes them into the machine code as compile-time constants and the per-call cost stays
that of flat arrays (no jitclass, no structured records in the tick).

A field of count ``None`` is a variable-length tail (one element per wheel, say): it may
only follow every fixed field, and each tail field holds ``n`` elements.
"""

from __future__ import annotations

import builtins
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

#: type -> (struct code, bytes per element)
TYPES: dict[str, tuple[str, int]] = {
    "char": ("s", 1),
    "u8": ("B", 1),
    "u16": ("H", 2),
    "u32": ("I", 4),
    "u64": ("Q", 8),
    "i64": ("q", 8),
    "f64": ("d", 8),
}


class LayoutError(ValueError):
    """A layout table that is inconsistent (overlap, gap in a contiguous group, ...)."""


@dataclass(frozen=True)
class Field:
    """One entry of a layout table.

    ``count``: number of elements (``None``: one per wheel, a variable-length tail).
    ``column``/``suffixes``: element names, ``column + suffix`` each (a single element is
    named ``column``); the default column is the field name. ``at``: an explicit offset
    (elements), otherwise the field follows the previous one.
    """

    name: str
    count: int | None = 1
    unit: str = ""
    doc: str = ""
    type: str = "f64"
    column: str | None = None
    suffixes: Sequence[str] = ()
    at: int | None = None

    @property
    def variable(self) -> bool:
        return self.count is None

    @property
    def itemsize(self) -> int:
        return TYPES[self.type][1]

    def columns(self, n: int = 0) -> list[str]:
        """Element names; a variable field of n elements is named column1 .. column<n>."""
        col = self.name if self.column is None else self.column
        if self.count is None:
            return [f"{col}{k + 1}" for k in range(n)]
        if self.count == 1 or self.type == "char":
            return [col]
        return [f"{col}{s}" for s in (self.suffixes or [str(k) for k in range(self.count)])]


class Layout:
    """An ordered table of fields with checked, generated offsets (in elements and bytes).

    ``contiguous`` names groups of fields that code addresses as one slice (e.g.
    ``st[S_P:S_OM + 3] = 0.0``): each group must be adjacent, in the order given.
    """

    def __init__(self, name: str, fields: Iterable[Field], contiguous: Mapping[str, Sequence[str]] | None = None):
        self.name = name
        self.fields: tuple[Field, ...] = tuple(fields)
        self._by_name: dict[str, Field] = {}
        self._offset: dict[str, int] = {}
        self._byte: dict[str, int] = {}
        self.groups: dict[str, tuple[str, ...]] = {k: tuple(v) for k, v in (contiguous or {}).items()}
        self._build()

    # -- building and checks ---------------------------------------------------------------

    def _fail(self, msg: str) -> None:
        raise LayoutError(f"layout {self.name!r}: {msg}")

    def _build(self) -> None:
        pos = 0
        seen_tail = False
        for f in self.fields:
            if f.name in self._by_name:
                self._fail(f"field {f.name!r} appears twice")
            if f.type not in TYPES:
                self._fail(f"field {f.name!r} has unknown type {f.type!r}")
            if f.count is not None and f.count < 1:
                self._fail(f"field {f.name!r} has count {f.count}")
            if f.count is not None and f.count > 1 and f.type != "char" and len(f.suffixes) not in (0, f.count):
                self._fail(f"field {f.name!r}: {len(f.suffixes)} element names for {f.count} elements")
            if f.variable:
                seen_tail = True
            elif seen_tail:
                self._fail(f"fixed field {f.name!r} follows a variable-length one")
            self._by_name[f.name] = f
            self._offset[f.name] = pos if f.at is None else f.at
            pos = self._offset[f.name] + (f.count or 0)
        # no overlap: sorted by offset, each fixed field ends where (or before) the next starts
        fixed = sorted((f for f in self.fields if not f.variable), key=lambda f: self._offset[f.name])
        for a, b in itertools.pairwise(fixed):
            end = self._offset[a.name] + (a.count or 0)
            if end > self._offset[b.name]:
                self._fail(f"fields {a.name!r} [{self._offset[a.name]}, {end}) and {b.name!r} "
                           f"[{self._offset[b.name]}, ...) overlap")
        self.size = max((self._offset[f.name] + (f.count or 0) for f in fixed), default=0)
        for f in self.fields:
            if f.variable:
                self._offset[f.name] = self.size  # a tail starts after the fixed part
        # byte offsets (wire messages): fixed fields packed in table order, no padding (only
        # for tables without explicit offsets)
        self.nbytes: int | None = None
        if all(f.at is None for f in self.fields):
            nb = 0
            for f in self.fields:
                if f.variable:
                    break
                self._byte[f.name] = nb
                nb += (f.count or 0) * f.itemsize
            self.nbytes = nb
        for group, names in self.groups.items():
            self._check_group(group, names)

    def _check_group(self, group: str, names: Sequence[str]) -> None:
        for n in names:
            if n not in self._by_name:
                self._fail(f"contiguous group {group!r} names unknown field {n!r}")
            if self._by_name[n].variable:
                self._fail(f"contiguous group {group!r} holds the variable-length field {n!r}")
        for a, b in itertools.pairwise(names):
            end = self._offset[a] + (self._by_name[a].count or 0)
            if end != self._offset[b]:
                self._fail(f"contiguous group {group!r}: {b!r} starts at {self._offset[b]}, not where {a!r} "
                           f"ends ({end})")

    # -- queries -----------------------------------------------------------------------------

    def __getitem__(self, name: str) -> Field:
        return self._by_name[name]

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def offset(self, name: str) -> int:
        """Offset of a field, in elements (plain ``int``: a compile-time constant to numba)."""
        if name not in self._offset:
            self._fail(f"no field {name!r}")
        return self._offset[name]

    def offsets(self, *names: str) -> tuple[int, ...]:
        return tuple(self.offset(n) for n in names)

    def slice(self, name: str) -> slice:
        f = self[name]
        if f.variable:
            return slice(self.offset(name), None)
        return slice(self.offset(name), self.offset(name) + (f.count or 0))

    def span(self, group: str) -> builtins.slice:
        """The slice covering a contiguous group (checked when the layout was built)."""
        names = self.groups[group]
        return slice(self.offset(names[0]), self.offset(names[-1]) + (self[names[-1]].count or 0))

    @property
    def fixed(self) -> tuple[Field, ...]:
        return tuple(f for f in self.fields if not f.variable)

    @property
    def tail(self) -> tuple[Field, ...]:
        return tuple(f for f in self.fields if f.variable)

    def columns(self, n: int = 0, names: Iterable[str] | None = None) -> list[str]:
        """Element names (CSV header) of the given fields (default: all, table order)."""
        fields = self.fields if names is None else [self[k] for k in names]
        return [c for f in fields for c in f.columns(n)]

    def indices(self, names: Iterable[str], n: int = 0) -> list[int]:
        """Element indices of the given fields, in the order given (a variable field: n)."""
        out: list[int] = []
        for k in names:
            f, o = self[k], self.offset(k)
            out.extend(range(o, o + (n if f.variable else (f.count or 0))))
        return out

    def byte_offset(self, name: str) -> int:
        if name not in self._byte:
            self._fail(f"no byte offset for {name!r} (a variable field, or a table with explicit offsets)")
        return self._byte[name]

    def struct_format(self) -> str:
        """``struct`` format of the fixed part, little endian, no padding."""
        parts = []
        for f in self.fixed:
            code = TYPES[f.type][0]
            parts.append(f"{f.count}{code}" if (f.count or 0) > 1 else code)
        return "<" + "".join(parts)
