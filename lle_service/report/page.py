"""The report's files: CSV tables and a static HTML page that embeds the figures by relative
path (open ``index.html`` from the report folder, or from the report run's artifacts). Each
figure is a PNG on the page linking to its SVG; warnings (mixed provenance, n < 5) are boxed
and table rows with too few runs are highlighted. Nothing on the page is wider than the
window: a table wider than it scrolls inside its own box, figures shrink to fit."""

from __future__ import annotations

import csv
import html
import math
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

_STYLE = """
body { font-family: sans-serif; max-width: 1300px; margin: 2em auto; padding: 0 1em;
       color: #222; }
p { overflow-wrap: anywhere; }
.table { max-width: 100%; overflow-x: auto; margin: 0.5em 0 1.5em; }
table { border-collapse: collapse; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; overflow-wrap: break-word; }
th { background: #f2f2f2; }
img { max-width: 100%; height: auto; margin: 0.5em 0; border: 1px solid #eee; }
.figures { display: grid; gap: 0 1em;
           grid-template-columns: repeat(auto-fill, minmax(min(560px, 100%), 1fr)); }
.figures img { width: 100%; }
.figures .wide { grid-column: 1 / -1; }
.note { color: #555; font-size: 0.9em; }
.warn { background: #fff3cd; border: 2px solid #d39e00; padding: 6px 10px; font-weight: bold; }
tr.small-n td { background: #fdecea; }
nav.contents { font-size: 0.9em; line-height: 1.6; }
"""


#: Where ``Page.contents`` puts its links once every section is known.
_CONTENTS = "<!-- contents -->"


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
        #: The level-2 headings, (anchor, text), in the order they were written.
        self.sections: list[tuple[str, str]] = []
        self._contents_skip: set[str] = set()

    def heading(self, text: str, level: int = 2) -> None:
        """A heading; a level-2 one gets an anchor (``contents`` links to it)."""
        if level != 2:
            self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")
            return
        base = anchor = slug(text).lower()
        taken = {a for a, _ in self.sections}
        number = 1
        while anchor in taken:  # two sections of one title (never yet): distinct anchors
            number += 1
            anchor = f"{base}-{number}"
        self.sections.append((anchor, text))
        self.parts.append(f'<h2 id="{html.escape(anchor)}">{html.escape(text)}</h2>')

    @contextmanager
    def inserting_at(self, index: int) -> Iterator[None]:
        """What is written inside the block goes at ``index`` of ``parts`` (a section made
        from the results of those below it, shown above them)."""
        saved, self.parts = self.parts, []
        try:
            yield
        finally:
            made, self.parts = self.parts, saved
            self.parts[index:index] = made

    def contents(self, skip: Sequence[str] = ()) -> None:
        """A line of links to the level-2 sections (all of them, written so far or not:
        the links are made when the page is written), but those titled in ``skip``."""
        self.parts.append(_CONTENTS)
        self._contents_skip = set(skip)

    def text(self, text: str, *, note: bool = False) -> None:
        cls = ' class="note"' if note else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def warning(self, text: str) -> None:
        """A boxed warning (mixed provenance, too few runs, an uninformative CI)."""
        self.parts.append(f'<p class="warn">{html.escape(text)}</p>')

    def image(self, path: Path, alt: str) -> None:
        """The PNG, linking to the SVG beside it (every figure is saved as both)."""
        self.parts.append(self._image(path, alt))

    def figures(self, figures: Sequence[tuple[Path, str]], wide: Sequence[Path] = ()) -> None:
        """(PNG, alt) figures side by side, as many per row as the window holds at a
        readable size (two on a laptop), one per row on a narrow window; a figure in
        ``wide`` (several panels side by side) has a row of its own."""
        self.parts.append('<div class="figures">' + "".join(
            self._image(p, alt, ' class="wide"' if p in wide else "") for p, alt in figures)
            + "</div>")

    def _image(self, path: Path, alt: str, attributes: str = "") -> str:
        rel = path.relative_to(self.root).as_posix()
        svg = path.with_suffix(".svg")
        target = svg.relative_to(self.root).as_posix() if svg.exists() else rel
        return (f'<a href="{html.escape(target)}"{attributes}><img src="{html.escape(rel)}" '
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
        self.parts.append(f'<div class="table"><table><tr>{head}</tr>{body}</table></div>')
        if csv_path is not None:
            self.csv_link(csv_path)

    def csv_link(self, path: Path) -> None:
        rel = html.escape(path.relative_to(self.root).as_posix())
        self.parts.append(f'<p class="note">CSV: <a href="{rel}">{rel}</a></p>')

    def write(self, path: Path) -> Path:
        links = " | ".join(f'<a href="#{html.escape(a)}">{html.escape(t)}</a>'
                           for a, t in self.sections if t not in self._contents_skip)
        parts = [f'<nav class="contents">Details: {links}</nav>' if p == _CONTENTS else p
                 for p in self.parts]
        document = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
                    f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
                    f"<title>{html.escape(self.title)}</title><style>{_STYLE}</style></head>"
                    f"<body>\n" + "\n".join(parts) + "\n</body></html>\n")
        path.write_text(document)
        return path
