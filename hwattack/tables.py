"""The one table type: rows of named values rendered as markdown (docs, run folders), CSV (the raw
values, for scripts) and a rich table (the terminal). Every table of the package and of the
benchmarks is one of these."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from typing import Any, Callable


def number(value: Any) -> str:
    """Three significant digits; large values in full; anything else as text."""
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


@dataclass(frozen=True)
class Column:
    key: str
    title: str = ""  # the header; the key when empty
    text: bool = False  # names are left-aligned, numbers right-aligned
    show: Callable[[Any], str] = number  # how a value reads in markdown and in the terminal

    @property
    def header(self) -> str:
        return self.title or self.key


@dataclass
class Table:
    columns: list[Column]
    rows: list[dict[str, Any]]
    title: str = ""
    legend: str = ""  # what the columns mean, under the table
    group_by: tuple[str, ...] = ()  # the terminal draws a rule where these values change
    csv_values: Callable[[dict[str, Any]], dict[str, Any]] | None = None  # a row's raw CSV fields; default: the columns' values

    def _cells(self, row: dict[str, Any]) -> list[str]:
        return [c.show(row[c.key]) if c.key in row else "" for c in self.columns]

    def markdown(self) -> str:
        head = "| " + " | ".join(c.header for c in self.columns) + " |"
        rule = "|" + "|".join("---" if c.text else "---:" for c in self.columns) + "|"
        body = ["| " + " | ".join(self._cells(r)) + " |" for r in self.rows]
        parts = [self.title, "\n".join([head, rule, *body]), self.legend]
        return "\n\n".join(p for p in parts if p) + "\n"

    def csv(self) -> str:
        raw = self.csv_values or (lambda r: {c.key: r.get(c.key) for c in self.columns})
        records = [raw(r) for r in self.rows]
        fields = list(records[0]) if records else [c.key for c in self.columns]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
        return buf.getvalue()

    def rich(self):
        from rich.table import Table as RichTable

        table = RichTable(title=self.title or None, caption=self.legend or None, caption_justify="left")
        for c in self.columns:
            table.add_column(c.header, justify="left" if c.text else "right")
        previous = None
        for r in self.rows:
            group = tuple(r.get(k) for k in self.group_by)
            if self.group_by and previous is not None and group != previous:
                table.add_section()
            previous = group
            table.add_row(*self._cells(r))
        return table


def text(key: str, title: str = "") -> Column:
    return Column(key, title, text=True)


def percent(value: Any) -> str:
    return f"{value:.0%}" if isinstance(value, (int, float)) else str(value)

