"""Fixed-width text tables, as the commands print them: a line of column titles, then one line
per row, each cell aligned in its column's width (a longer cell pushes the rest right)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import IO, Literal


@dataclass(frozen=True)
class Column:
    title: str
    width: int
    align: Literal["<", ">"] = ">"


@dataclass(frozen=True)
class Table:
    columns: tuple[Column, ...]
    sep: str = ""  # between two cells
    indent: str = ""  # before the first
    strip: bool = False  # drop trailing blanks (rows whose last cells are empty)

    def line(self, cells: Iterable[object]) -> str:
        """One row; cells are formatted with str(), missing last cells are blank."""
        cells = list(cells)
        cells += [""] * (len(self.columns) - len(cells))
        text = self.indent + self.sep.join(
            f"{cell!s:{c.align}{c.width}}" for c, cell in zip(self.columns, cells, strict=True))
        return text.rstrip() if self.strip else text

    def header(self) -> str:
        return self.line(c.title for c in self.columns)

    def write(self, out: IO[str], rows: Iterable[Iterable[object]]) -> None:
        """The header line, then each row's."""
        out.write(self.header() + "\n")
        for row in rows:
            out.write(self.line(row) + "\n")
