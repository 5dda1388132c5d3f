"""Layout tables: generated offsets, and the checks that refuse a bad table when it is built."""

from __future__ import annotations

import pytest

from atlas_cueing import conditioning, washout
from atlas_cueing.layout import Field, Layout, LayoutError


def test_offsets_follow_the_table_and_names_come_with_suffixes():
    t = Layout("t", [Field("q", 4, column="q", suffixes="wxyz"), Field("p", 3, column="", suffixes="xyz"),
                     Field("k"), Field("w", None)])
    assert t.offsets("q", "p", "k", "w") == (0, 4, 7, 8)
    assert t.size == 8 and t.slice("p") == slice(4, 7) and t.slice("w") == slice(8, None)
    assert t.columns(2) == ["qw", "qx", "qy", "qz", "x", "y", "z", "k", "w1", "w2"]
    assert t.indices(["k", "w"], n=2) == [7, 8, 9]
    assert t.struct_format() == "<4d3dd"
    assert t.byte_offset("k") == 56 and t.nbytes == 64
    assert Layout("u", [Field("dc", 3)]).columns() == ["dc0", "dc1", "dc2"]


def test_an_overlap_is_refused():
    with pytest.raises(LayoutError, match="overlap"):
        Layout("t", [Field("a", 3), Field("b", 2, at=2)])


def test_a_gap_in_a_contiguous_group_is_refused():
    fields = [Field("p", 3), Field("v", 3), Field("x"), Field("om", 3)]
    with pytest.raises(LayoutError, match="contiguous group 'motion'"):
        Layout("t", fields, contiguous={"motion": ("p", "v", "om")})
    assert Layout("t", fields, contiguous={"motion": ("p", "v", "x", "om")}).span("motion") == slice(0, 10)


@pytest.mark.parametrize(
    "fields",
    [[Field("a"), Field("a")], [Field("a", None), Field("b")], [Field("a", 0)], [Field("a", 3, suffixes="xy")]],
    ids=["duplicate", "fixed-after-tail", "empty", "names"],
)
def test_inconsistent_tables_are_refused(fields):
    with pytest.raises(LayoutError):
        Layout("t", fields)


def test_washout_constants_are_plain_ints_numba_can_freeze():
    names = [n for n in dir(washout) if n[:2] in ("F_", "P_", "S_", "C_") or n.startswith("N_")]
    assert len(names) > 30
    for n in names:
        assert type(getattr(washout, n)) is int, n
    # the slots are the table's: in order, each where the one before it ends, nothing shared
    for table in (washout.FILTERS, washout.PARAMS, washout.STATE):
        end = 0
        for f in table.fields:
            assert table.offset(f.name) == end, (table, f.name)
            end += f.count
        assert end == table.size
    assert washout.N_STATE == washout.STATE.size and washout.S_BLEND_STEP == washout.S_BLEND + 1
    # _initialise zeroes st[S_P:S_OM + 3]: the table checks p, v, a, om are contiguous
    assert washout.STATE.span("motion") == slice(washout.S_P, washout.S_OM + 3)


def test_conditioning_segment_layout():
    c = conditioning
    assert (c.SEG_T, c.SEG_FADE, c.SEG_X, c.SEG_XD, c.SEG_OFF, c.SEG_Q, c.SEG_QOFF, c.SEG_HMAX, c.SEG_LEN) == \
        (0, 1, 2, 8, 14, 20, 24, 27, 28)
    assert all(type(getattr(c, n)) is int for n in dir(c) if n.startswith("SEG_"))
