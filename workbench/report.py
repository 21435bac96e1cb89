"""Reports: one self-contained HTML file plus Markdown and CSV, rendered from result objects.

A :class:`Report` is a list of :class:`Section` s, each with paragraphs, :class:`Table` s and
:class:`Figure` s. Section builders (:mod:`workbench.report_sections`) make sections from the
JSON forms of the workflows' result objects (identification, bank design, training run,
evaluation, reproduced tables, session traces); this module only lays them out:

* ``report.html``: everything in one file; every image is a base64 ``data:`` URI (SVG for the
  line plots drawn here, so lines and labels stay crisp at any zoom; PNG for a figure that
  comes as a picture), no scripts, no style sheets or fonts from elsewhere, so it opens offline
  and can be mailed. Wide tables scroll sideways inside the page instead of widening it.
* ``report.md``: the same text and tables; images as PNG files in ``images/`` beside it (and
  the SVG beside each PNG it has).
* ``<table-id>.csv``: every table, one file each, plain numbers (no rounding beyond 10
  significant digits).
* ``report.json``: the report's structure (sections, tables, figure titles and file names)
  with the provenance of its inputs, so a report can be checked without parsing HTML.

Column headers: the CSV and JSON files keep the field names (``torque_budget_nm``); the HTML and
Markdown show them in words with units (``Torque budget [N·m]``) through :func:`column_label`,
the one place where a field name becomes a header.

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


#: Field names whose header the rules of :func:`column_label` would not spell well.
HEADER_LABELS: dict[str, str] = {
    "kp": "Kp", "ki": "Ki", "kd": "Kd", "aic": "AIC", "sha256": "SHA-256", "std": "Std",
    "fit_percent": "Validation fit [%]",
    "sim_overshoot_percent": "Overshoot, simulated [%]",
    "human_pd_1": "Human PD 1 (Kp, Kd)", "human_pd_2": "Human PD 2 (Kp, Kd)",
    "machine_pid_1": "Machine PID 1 (Kp, Ki, Kd)", "machine_pid_2": "Machine PID 2 (Kp, Ki, Kd)",
    "paper_value": "Paper: value", "paper_human_action_mse": "Paper: human action MSE",
    "paper_tracking_mse": "Paper: tracking MSE",
    "human_action_rms_fraction": "Human action RMS / dp max",
    "max_pressure_difference_n": "Max pressure difference (dp max) [N]",
    "n_seeds": "Seeds", "value_std": "Value std",
    "rom_plantar_rad": "Range of motion, plantar [rad]", "rom_dorsi_rad": "Range of motion, dorsal [rad]",
    "tracking_term": "-mu sum r_m", "comfort_term": "-kappa sum r_c", "effort_term": "+rho sum r_e",
    "indicator_changes_per_s": "Indicator changes [1/s]", "followed_percent": "Changes followed [%]",
    "rest_percent": "At rest [%]",
}
#: Unit suffixes of field names (``_``-separated, longest first) and how a header writes them.
UNIT_SUFFIXES: tuple[tuple[str, str], ...] = (
    ("nm_s_per_rad", "N·m·s/rad"), ("nm2_per_s", "N²·m²/s"), ("nm_per_rad", "N·m/rad"), ("rad2_s", "rad²·s"),
    ("kg_m2", "kg·m²"), ("deg_s", "deg/s"), ("rad_s", "rad/s"), ("deg2", "deg²"), ("n2", "N²"), ("nm", "N·m"),
    ("n", "N"), ("deg", "deg"), ("rad", "rad"), ("s", "s"), ("hz", "Hz"), ("db", "dB"), ("percent", "%"),
    ("m", "m"), ("utc", "UTC"),
)
#: Abbreviations written in capitals inside headers.
_ACRONYMS = {"mse": "MSE", "rms": "RMS", "ise": "ISE", "pid": "PID", "pd": "PD", "aic": "AIC", "utc": "UTC",
             "fopdt": "FOPDT", "sopdt": "SOPDT", "dp": "dp"}
#: Columns that by convention hold field names in their cells (a parameter table's ``parameter``).
NAME_COLUMNS: tuple[str, ...] = ("parameter", "quantity")
#: Trailing statistics (``tracking_mse_deg2_mean``) put before the unit.
_STATISTICS = ("mean", "std", "min", "max", "median")


def column_label(name: str) -> str:
    """A field name as a table header in words with its unit: ``torque_budget_nm`` -> ``Torque budget [N·m]``.

    :data:`HEADER_LABELS` first; otherwise a unit suffix of :data:`UNIT_SUFFIXES` becomes
    ``[unit]`` (``_utc``: ``(UTC)``), the remaining words are joined by spaces with the first
    capitalised and the abbreviations of ``_ACRONYMS`` in capitals. Anything that is not a
    ``snake_case`` name is returned unchanged. The report's HTML and Markdown headers (and the
    cells of columns that hold field names) go through here; CSV and JSON keep the names.
    """
    if name in HEADER_LABELS:
        return HEADER_LABELS[name]
    if not re.fullmatch(r"[a-z][a-z0-9_-]*", name):
        return name
    words, unit = name.split("_"), ""
    stat = [words.pop()] if len(words) > 2 and words[-1] in _STATISTICS else []   # tracking_mse_deg2_mean
    for suffix, text in UNIT_SUFFIXES:
        tail = suffix.split("_")
        if len(words) > len(tail) and words[-len(tail):] == tail:
            words, unit = words[:-len(tail)], (" (UTC)" if suffix == "utc" else f" [{text}]")
            break
    words = [_ACRONYMS.get(w, w) for w in words + stat]
    text = " ".join(words)
    return text[:1].upper() + text[1:] + unit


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
        Field names of the columns, units in the names (``tracking_mse_deg2``); the CSV and
        JSON use them as they are, HTML and Markdown show :attr:`headers`.
    rows : tuple of tuple
        Cell values (numbers, strings, None).
    note : str
        A sentence under the table (sources, caveats).
    name_columns : tuple of str
        Columns whose cells are field names (``parameter``: ``gain_n``), shown like headers in
        HTML and Markdown (:func:`column_label`); default :data:`NAME_COLUMNS`.
    """

    id: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    note: str = ""
    name_columns: tuple[str, ...] = NAME_COLUMNS

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.id):
            raise ValueError(f"table id {self.id!r} must be lower-case letters, digits, '-', '_'")
        for i, r in enumerate(self.rows):
            if len(r) != len(self.columns):
                raise ValueError(f"table {self.id}: row {i} has {len(r)} cells, {len(self.columns)} columns")

    @classmethod
    def from_records(cls, id: str, title: str, records: Sequence[Mapping[str, Any]],
                     columns: Sequence[str] | None = None, note: str = "",
                     name_columns: Sequence[str] = NAME_COLUMNS) -> "Table":
        """Build from dicts (columns: the given ones, else the union of keys in first-seen order)."""
        if columns is None:
            cols: list[str] = []
            for r in records:
                cols.extend(k for k in r if k not in cols)
            columns = cols
        return cls(id, title, tuple(columns), tuple(tuple(r.get(c) for c in columns) for r in records), note,
                   tuple(name_columns))

    @property
    def headers(self) -> tuple[str, ...]:
        """The column headers in words with units (:func:`column_label`)."""
        return tuple(column_label(c) for c in self.columns)

    def _cells(self) -> list[list[str]]:
        """Every cell as shown in HTML and Markdown (numbers rounded, field names in words)."""
        named = {i for i, c in enumerate(self.columns) if c in self.name_columns}
        return [[column_label(v) if i in named and isinstance(v, str) else _fmt(v) for i, v in enumerate(r)]
                for r in self.rows]

    def to_csv(self) -> str:

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        for r in self.rows:
            w.writerow(["" if v is None else (f"{v:.10g}" if isinstance(v, float) else v) for v in r])
        return buf.getvalue()

    def to_markdown(self) -> str:
        head = "| " + " | ".join(h.replace("|", "\\|") for h in self.headers) + " |"
        sep = "|" + "|".join("---" for _ in self.columns) + "|"
        body = ["| " + " | ".join(v.replace("|", "\\|") for v in r) + " |" for r in self._cells()]
        out = [f"**{self.title}**", "", head, sep, *body]
        if self.note:
            out += ["", f"*{self.note}*"]
        return "\n".join(out)

    def to_html(self) -> str:
        # text columns (every value a string) are left-aligned, numbers right-aligned
        text = [all(isinstance(r[i], str) for r in self.rows if r[i] is not None) for i in range(len(self.columns))]
        cls = [' class="t"' if t else "" for t in text]
        head = "".join(f'<th scope="col"{k} title="{html.escape(c)}">{html.escape(h)}</th>'
                       for c, h, k in zip(self.columns, self.headers, cls))
        body = "".join("<tr>" + "".join(f"<td{k}>{html.escape(v)}</td>" for v, k in zip(r, cls)) + "</tr>"
                       for r in self._cells())
        note = f'<p class="note">{html.escape(self.note)}</p>' if self.note else ""
        return (f'<figure class="table" id="table-{self.id}"><figcaption>{html.escape(self.title)}</figcaption>'
                f'<div class="table-scroll"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'
                f"{note}</figure>")

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "title": self.title, "columns": list(self.columns), "headers": list(self.headers),
                "rows": [list(r) for r in self.rows], "note": self.note}


@dataclass(frozen=True)
class Figure:
    """A rendered plot.

    Attributes
    ----------
    id : str
        File-name-safe identifier (``images/<id>.png``, ``images/<id>.svg``).
    title : str
    png : bytes
        The PNG image (Markdown, and HTML when there is no SVG).
    caption : str
    svg : bytes or None
        The same figure as SVG (vector: crisp lines at any zoom), embedded in the HTML.
    """

    id: str
    title: str
    png: bytes = field(repr=False)
    caption: str = ""
    svg: bytes | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.id):
            raise ValueError(f"figure id {self.id!r} must be lower-case letters, digits, '-', '_'")
        if not self.png.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError(f"figure {self.id}: not PNG data")
        if self.svg is not None and b"<svg" not in self.svg[:2000]:
            raise ValueError(f"figure {self.id}: not SVG data")

    @classmethod
    def from_matplotlib(cls, id: str, title: str, fig: Any, caption: str = "", dpi: int = 90,
                        svg: bool = True) -> "Figure":
        """Render a matplotlib figure to PNG and (``svg``) SVG, and close it.

        The SVG carries no creation date, so the same figure gives the same bytes.
        """
        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        vector = io.BytesIO() if svg else None
        try:
            fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
            if vector is not None:
                fig.savefig(vector, format="svg", bbox_inches="tight", metadata={"Date": None})
        finally:
            plt.close(fig)
        return cls(id, title, buf.getvalue(), caption, None if vector is None else vector.getvalue())

    def data_uri(self) -> str:
        """The HTML's image: the SVG when there is one, else the PNG (base64 ``data:`` URI)."""
        if self.svg is not None:
            return "data:image/svg+xml;base64," + base64.b64encode(self.svg).decode("ascii")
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
                "figures": [{"id": f.id, "title": f.title, "caption": f.caption, "file": f"images/{f.id}.png",
                             "svg": None if f.svg is None else f"images/{f.id}.svg"} for f in self.figures],
                "subsections": [s.to_dict() for s in self.subsections]}


_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem;
color:#1b1f23;line-height:1.45}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #bbb;margin-top:2.5rem}
.table-scroll{overflow-x:auto;max-width:100%;margin:.5rem 0}
table{border-collapse:collapse;font-size:.85rem}
th,td{border:1px solid #ccc;padding:.25rem .4rem;text-align:right;vertical-align:bottom}
th{background:#f0f0f0;font-weight:600;white-space:normal;min-width:4em}
td{white-space:nowrap;font-variant-numeric:tabular-nums;vertical-align:top}
td:first-child,th:first-child{text-align:left;white-space:normal;min-width:8em}
td.t,th.t{text-align:left}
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
        """Write ``report.html``, ``report.md``, ``images/*.png`` (``.svg``), ``<table>.csv`` and ``report.json``.

        Returns the paths by role (``html``, ``markdown``, ``json`` and ``csv:<table id>``).
        """

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        for fig in self.figures():
            p = out / "images" / f"{fig.id}.png"
            with atomic_open(p, "wb") as fh:
                fh.write(fig.png)
            if fig.svg is not None:
                with atomic_open(p.with_suffix(".svg"), "wb") as fh:
                    fh.write(fig.svg)
        for t in self.tables():
            paths[f"csv:{t.id}"] = write_text_atomic(out / f"{t.id}.csv", t.to_csv())
        paths["markdown"] = write_text_atomic(out / "report.md", self.to_markdown())
        paths["json"] = write_json_atomic(out / "report.json", jsonable(self.to_dict(), non_finite="name"))
        paths["html"] = write_text_atomic(out / "report.html", self.to_html())
        return paths


__all__ = ["REPORT_SCHEMA", "HEADER_LABELS", "UNIT_SUFFIXES", "NAME_COLUMNS",
           "column_label", "Table", "Figure", "Section", "Report"]
