"""The report's files: CSV tables and a static HTML page that embeds the figures by relative
path (open ``index.html`` from the report folder, or from the report run's artifacts). Each
figure is a PNG on the page linking to its SVG; warnings (mixed provenance, n < 5) are boxed
and table rows with too few runs are highlighted."""

from __future__ import annotations

import csv
import html
import math
import re
from pathlib import Path
from typing import Any, Sequence

_STYLE = """
body { font-family: sans-serif; max-width: 1300px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
th { background: #f2f2f2; }
img { max-width: 100%; margin: 0.5em 0; border: 1px solid #eee; }
.note { color: #555; font-size: 0.9em; }
.warn { background: #fff3cd; border: 2px solid #d39e00; padding: 6px 10px; font-weight: bold; }
tr.small-n td { background: #fdecea; }
"""


def slug(text: str) -> str:
    """A file-name-safe form of an env or metric name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "x"


def format_cell(value: Any) -> str:
    """Floats to 4 significant digits (NaN as '-'), everything else as str."""
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """A CSV table with full-precision numbers (floats as repr, NaN as empty)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for row in rows:
            writer.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
    return path


class Page:
    """An HTML page assembled section by section; links are relative to ``root``."""

    def __init__(self, root: Path, title: str):
        self.root = root
        self.title = title
        self.parts: list[str] = [f"<h1>{html.escape(title)}</h1>"]

    def heading(self, text: str, level: int = 2) -> None:
        self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def text(self, text: str, *, note: bool = False) -> None:
        cls = ' class="note"' if note else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def warning(self, text: str) -> None:
        """A boxed warning (mixed provenance, too few runs, an uninformative CI)."""
        self.parts.append(f'<p class="warn">{html.escape(text)}</p>')

    def image(self, path: Path, alt: str) -> None:
        """The PNG, linking to the SVG beside it (every figure is saved as both)."""
        rel = path.relative_to(self.root).as_posix()
        svg = path.with_suffix(".svg")
        target = svg.relative_to(self.root).as_posix() if svg.exists() else rel
        self.parts.append(f'<a href="{html.escape(target)}"><img src="{html.escape(rel)}" '
                          f'alt="{html.escape(alt)}"></a>')

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]],
              csv_path: Path | None = None, marked: Sequence[bool] | None = None) -> None:
        """A table; rows whose ``marked`` entry is true are highlighted (too few runs)."""
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        flags = list(marked) if marked is not None else [False] * len(rows)
        body = "".join(
            ('<tr class="small-n">' if flag else "<tr>")
            + "".join(f"<td>{html.escape(format_cell(v))}</td>" for v in row) + "</tr>"
            for row, flag in zip(rows, flags)
        )
        self.parts.append(f"<table><tr>{head}</tr>{body}</table>")
        if csv_path is not None:
            self.csv_link(csv_path)

    def csv_link(self, path: Path) -> None:
        rel = html.escape(path.relative_to(self.root).as_posix())
        self.parts.append(f'<p class="note">CSV: <a href="{rel}">{rel}</a></p>')

    def write(self, path: Path) -> Path:
        document = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
                    f"<title>{html.escape(self.title)}</title><style>{_STYLE}</style></head>"
                    f"<body>\n" + "\n".join(self.parts) + "\n</body></html>\n")
        path.write_text(document)
        return path
