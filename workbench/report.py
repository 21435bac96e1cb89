"""Reports: one self-contained HTML file plus Markdown and CSV, rendered from result objects.

A :class:`Report` is a list of :class:`Section` s, each with paragraphs, :class:`Table` s and
:class:`Figure` s. Section builders (:mod:`workbench.report_sections`) make sections from the
JSON forms of the workflows' result objects (identification, bank design, training run,
evaluation, reproduced tables, session traces); this module only lays them out:

* ``report.html``: everything in one file; every image is a base64 PNG ``data:`` URI, no
  scripts, no style sheets or fonts from elsewhere, so it opens offline and can be mailed.
* ``report.md``: the same text and tables; images as PNG files in ``images/`` beside it.
* ``<table-id>.csv``: every table, one file each, plain numbers (no rounding beyond 10
  significant digits).
* ``report.json``: the report's structure (sections, tables, figure titles and file names)
  with the provenance of its inputs, so a report can be checked without parsing HTML.

Every file is written atomically (:mod:`submodels.io`); :meth:`Report.write` writes into a
directory the caller provides (the subject workspace stages it and commits the directory as
one versioned artifact).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from submodels.errors import InputError
from submodels.io import atomic_open, jsonable, write_json_atomic, write_text_atomic

REPORT_SCHEMA = "dammrl.report/1"
_ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]*$")


def _fmt(value: Any, digits: int = 4) -> str:
    """Human-readable cell: floats to ``digits`` significant digits, None as an em dash."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value != 0 and (abs(value) >= 1e6 or abs(value) < 1e-3):
            return f"{value:.{digits - 1}e}"
        return f"{value:.{digits}g}" if abs(value) < 10 ** digits else f"{value:.0f}"
    return str(value)


#: Figure file formats a ``--plot PATH`` may name, by suffix.
FIGURE_FORMATS: tuple[str, ...] = ("png", "pdf", "svg")


def figure_format(path: str | Path, *, option: str = "--plot") -> str:
    """The matplotlib ``format=`` of a figure file, from its suffix (``.png``, ``.pdf``, ``.svg``).

    Raises
    ------
    submodels.errors.InputError
        For another suffix (the message names ``option``).
    """
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in FIGURE_FORMATS:
        raise InputError(f"{option} {path}: the file name must end in one of "
                         f"{', '.join('.' + f for f in FIGURE_FORMATS)}", column=option)
    return fmt


def new_figure(figsize: tuple[float, float]) -> Any:
    """A matplotlib figure on its own Agg canvas (the object API).

    Library figures never go through pyplot's ``matplotlib.use``, so a notebook's backend is
    never switched; the figure renders with ``savefig`` to any format matplotlib knows.

    Parameters
    ----------
    figsize : (float, float)
        Width and height [inch].

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


@dataclass(frozen=True)
class Table:
    """A table with named columns.

    Attributes
    ----------
    id : str
        File-name-safe identifier (the CSV is ``<id>.csv``).
    title : str
    columns : tuple of str
        Column headers, units in the names (``tracking_mse_deg2``).
    rows : tuple of tuple
        Cell values (numbers, strings, None).
    note : str
        A sentence under the table (sources, caveats).
    """

    id: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    note: str = ""

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.id):
            raise ValueError(f"table id {self.id!r} must be lower-case letters, digits, '-', '_'")
        for i, r in enumerate(self.rows):
            if len(r) != len(self.columns):
                raise ValueError(f"table {self.id}: row {i} has {len(r)} cells, {len(self.columns)} columns")

    @classmethod
    def from_records(cls, id: str, title: str, records: Sequence[Mapping[str, Any]],
                     columns: Sequence[str] | None = None, note: str = "") -> "Table":
        """Build from dicts (columns: the given ones, else the union of keys in first-seen order)."""
        if columns is None:
            cols: list[str] = []
            for r in records:
                cols.extend(k for k in r if k not in cols)
            columns = cols
        return cls(id, title, tuple(columns), tuple(tuple(r.get(c) for c in columns) for r in records), note)

    def to_csv(self) -> str:

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        for r in self.rows:
            w.writerow(["" if v is None else (f"{v:.10g}" if isinstance(v, float) else v) for v in r])
        return buf.getvalue()

    def to_markdown(self) -> str:
        head = "| " + " | ".join(self.columns) + " |"
        sep = "|" + "|".join("---" for _ in self.columns) + "|"
        body = ["| " + " | ".join(_fmt(v).replace("|", "\\|") for v in r) + " |" for r in self.rows]
        out = [f"**{self.title}**", "", head, sep, *body]
        if self.note:
            out += ["", f"*{self.note}*"]
        return "\n".join(out)

    def to_html(self) -> str:
        head = "".join(f"<th>{html.escape(c)}</th>" for c in self.columns)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>" for r in self.rows)
        note = f'<p class="note">{html.escape(self.note)}</p>' if self.note else ""
        return (f'<figure class="table" id="table-{self.id}"><figcaption>{html.escape(self.title)}</figcaption>'
                f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>{note}</figure>")

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "title": self.title, "columns": list(self.columns),
                "rows": [list(r) for r in self.rows], "note": self.note}


@dataclass(frozen=True)
class Figure:
    """A rendered plot.

    Attributes
    ----------
    id : str
        File-name-safe identifier (``images/<id>.png``).
    title : str
    png : bytes
        The PNG image.
    caption : str
    """

    id: str
    title: str
    png: bytes = field(repr=False)
    caption: str = ""

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.id):
            raise ValueError(f"figure id {self.id!r} must be lower-case letters, digits, '-', '_'")
        if not self.png.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError(f"figure {self.id}: not PNG data")

    @classmethod
    def from_matplotlib(cls, id: str, title: str, fig: Any, caption: str = "", dpi: int = 90) -> "Figure":
        """Render a matplotlib figure to PNG (and close it)."""
        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        try:
            fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
        finally:
            plt.close(fig)
        return cls(id, title, buf.getvalue(), caption)

    def data_uri(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode("ascii")

    def to_html(self) -> str:
        cap = html.escape(self.title + (f" — {self.caption}" if self.caption else ""))
        return (f'<figure class="plot" id="figure-{self.id}"><img alt="{html.escape(self.title)}" '
                f'src="{self.data_uri()}"><figcaption>{cap}</figcaption></figure>')

    def to_markdown(self) -> str:
        cap = f"\n\n*{self.caption}*" if self.caption else ""
        return f"![{self.title}](images/{self.id}.png){cap}"


@dataclass(frozen=True)
class Section:
    """One report section.

    Attributes
    ----------
    id : str
        Anchor (``<section id=...>``), e.g. ``identification``.
    title : str
    paragraphs : tuple of str
        Plain text paragraphs (escaped in HTML).
    tables, figures : tuple
    subsections : tuple of Section
    """

    id: str
    title: str
    paragraphs: tuple[str, ...] = ()
    tables: tuple[Table, ...] = ()
    figures: tuple[Figure, ...] = ()
    subsections: tuple["Section", ...] = ()

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.id):
            raise ValueError(f"section id {self.id!r} must be lower-case letters, digits, '-', '_'")

    def walk_tables(self):
        yield from self.tables
        for s in self.subsections:
            yield from s.walk_tables()

    def walk_figures(self):
        yield from self.figures
        for s in self.subsections:
            yield from s.walk_figures()

    def to_html(self, level: int = 2) -> str:
        parts = [f'<section id="{self.id}"><h{level}>{html.escape(self.title)}</h{level}>']
        parts += [f"<p>{html.escape(p)}</p>" for p in self.paragraphs]
        parts += [t.to_html() for t in self.tables]
        parts += [f.to_html() for f in self.figures]
        parts += [s.to_html(min(level + 1, 6)) for s in self.subsections]
        parts.append("</section>")
        return "\n".join(parts)

    def to_markdown(self, level: int = 2) -> str:
        parts = [f"{'#' * level} {self.title}"]
        parts += list(self.paragraphs)
        parts += [t.to_markdown() for t in self.tables]
        parts += [f.to_markdown() for f in self.figures]
        parts += [s.to_markdown(min(level + 1, 6)) for s in self.subsections]
        return "\n\n".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "title": self.title, "paragraphs": list(self.paragraphs),
                "tables": [t.to_dict() for t in self.tables],
                "figures": [{"id": f.id, "title": f.title, "caption": f.caption, "file": f"images/{f.id}.png"}
                            for f in self.figures],
                "subsections": [s.to_dict() for s in self.subsections]}


_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem;
color:#1b1f23;line-height:1.45}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #bbb;margin-top:2.5rem}
table{border-collapse:collapse;margin:.5rem 0;font-size:.9rem}
th,td{border:1px solid #ccc;padding:.25rem .5rem;text-align:right}th{background:#f0f0f0}
td:first-child,th:first-child{text-align:left}
figure{margin:1rem 0}figcaption{font-weight:600;margin-bottom:.3rem}
figure.plot figcaption{font-weight:400;font-style:italic;margin-top:.3rem}
img{max-width:100%;height:auto;border:1px solid #ddd}
.note{font-size:.85rem;color:#555;margin:.2rem 0}
nav ul{columns:2}
"""


@dataclass(frozen=True)
class Report:
    """A whole report.

    Attributes
    ----------
    title : str
    sections : tuple of Section
    meta : dict
        Free-form provenance (subject, inputs with checksums, versions, time), kept in
        ``report.json`` and shown in no section unless a section builder puts it there.
    """

    title: str
    sections: tuple[Section, ...]
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        ids = [s.id for s in self.sections]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate section ids: {ids}")
        tids = [t.id for s in self.sections for t in s.walk_tables()]
        fids = [f.id for s in self.sections for f in s.walk_figures()]
        for name, seq in (("table", tids), ("figure", fids)):
            dup = sorted({x for x in seq if seq.count(x) > 1})
            if dup:
                raise ValueError(f"duplicate {name} ids: {dup}")

    def tables(self) -> list[Table]:
        return [t for s in self.sections for t in s.walk_tables()]

    def figures(self) -> list[Figure]:
        return [f for s in self.sections for f in s.walk_figures()]

    def to_html(self) -> str:
        nav = "".join(f'<li><a href="#{s.id}">{html.escape(s.title)}</a></li>' for s in self.sections)
        body = "\n".join(s.to_html() for s in self.sections)
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>"
                f"<h1>{html.escape(self.title)}</h1><nav><ul>{nav}</ul></nav>\n{body}\n</body></html>\n")

    def to_markdown(self) -> str:
        toc = "\n".join(f"- [{s.title}](#{s.id})" for s in self.sections)
        return f"# {self.title}\n\n{toc}\n\n" + "\n\n".join(s.to_markdown() for s in self.sections) + "\n"

    def to_dict(self) -> dict[str, Any]:
        return {"schema": REPORT_SCHEMA, "title": self.title, "meta": dict(self.meta),
                "sections": [s.to_dict() for s in self.sections]}

    def write(self, out_dir: str | Path) -> dict[str, Path]:
        """Write ``report.html``, ``report.md``, ``images/*.png``, ``<table>.csv`` and ``report.json``.

        Returns the paths by role (``html``, ``markdown``, ``json`` and ``csv:<table id>``).
        """

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        for fig in self.figures():
            p = out / "images" / f"{fig.id}.png"
            with atomic_open(p, "wb") as fh:
                fh.write(fig.png)
        for t in self.tables():
            paths[f"csv:{t.id}"] = write_text_atomic(out / f"{t.id}.csv", t.to_csv())
        paths["markdown"] = write_text_atomic(out / "report.md", self.to_markdown())
        paths["json"] = write_json_atomic(out / "report.json", jsonable(self.to_dict(), non_finite="name"))
        paths["html"] = write_text_atomic(out / "report.html", self.to_html())
        return paths


__all__ = ["REPORT_SCHEMA", "Table", "Figure", "Section", "Report"]
