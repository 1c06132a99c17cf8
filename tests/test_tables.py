"""The one table printer: columns aligned in their widths, longer cells pushing the rest."""

from __future__ import annotations

import io

from sdc_hil.tables import Column, Table


def test_header_and_rows_are_aligned_in_their_columns() -> None:
    t = Table((Column("name", 6, "<"), Column("value", 8)))
    out = io.StringIO()
    t.write(out, [["a", "1.5"], ["longer", "-2"]])
    assert out.getvalue() == "name     value\na          1.5\nlonger      -2\n"


def test_a_long_cell_pushes_the_rest_and_missing_cells_are_blank() -> None:
    t = Table((Column("", 3, "<"), Column("x", 4), Column("y", 4)), sep=" ", indent="  ")
    assert t.header() == "         x    y"
    assert t.line(["abcdef", 1]) == "  abcdef    1     "
    assert Table(t.columns, strip=True).line(["ab", 1]) == "ab    1"
