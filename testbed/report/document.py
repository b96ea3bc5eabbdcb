"""A small document model and its two renderers: self-contained HTML and an A4 PDF.

A :class:`Document` is a list of :class:`Section`; a section is a list of blocks
(:class:`Heading`, :class:`Paragraph`, :class:`Banner`, :class:`FigureBlock`,
:class:`Table`, :class:`Preformatted`). The run report (and a sweep's, later) builds a
Document; :func:`render_html` and :func:`render_pdf` show the same blocks in the same
order, so the two files carry the same content.

HTML: one file, CSS inline, figures as base64 PNG ``<img>``, no scripts and no external
resource. PDF: matplotlib's ``PdfPages`` on A4 pages; text and tables are drawn as text,
figures are placed as images at the width they were designed for (A4 text width), each
section starts a new page.
"""
from __future__ import annotations

import base64
import html
import io
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # noqa: E402  (a report never opens a window)
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.backends.backend_pdf import PdfPages  # noqa: E402

__all__ = ["Heading", "Paragraph", "Banner", "FigureBlock", "Table", "Preformatted", "Section", "Document",
           "render_html", "render_pdf", "A4_SIZE_IN", "TEXT_WIDTH_IN", "FIGURE_DPI"]

#: A4 portrait, inches.
A4_SIZE_IN = (8.27, 11.69)
#: Width of the text block on an A4 page (about 2 cm margins), inches: figures are made this wide.
TEXT_WIDTH_IN = 7.0
#: Resolution of the figure images (HTML and PDF).
FIGURE_DPI = 130

_MARGIN_IN = (A4_SIZE_IN[0] - TEXT_WIDTH_IN) / 2
_TOP_IN = 0.7
_BOTTOM_IN = 0.7


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Paragraph:
    text: str


@dataclass
class Banner:
    """A prominent box: ``kind`` "error" (red) or "note" (amber). ``text`` is its headline
    (bold); ``detail``, optional, follows it in normal weight (the notes behind a verdict)."""

    text: str
    kind: str = "error"
    detail: str = ""


@dataclass
class FigureBlock:
    """A matplotlib figure (rendered once to PNG) with a caption."""

    figure: object
    caption: str
    ident: str = ""
    png: bytes = b""

    def __post_init__(self):
        buf = io.BytesIO()
        self.figure.savefig(buf, format="png", dpi=FIGURE_DPI)
        self.png = buf.getvalue()
        self.size_in = tuple(self.figure.get_size_inches())
        plt.close(self.figure)


@dataclass
class Table:
    """A table: header row, body rows of strings; ``marks[i][j]`` a CSS class or "" per cell.

    ``marks`` classes: "diff" (highlighted: differs), "bad" (failure), "ok", "muted".
    """

    header: list
    rows: list
    caption: str = ""
    marks: list | None = None
    notes: str = ""
    ident: str = ""
    align: str = ""
    """Per column "l" or "r" (default: first column left, the others right)."""

    def column_align(self, j: int) -> str:
        return self.align[j] if j < len(self.align) else ("l" if j == 0 else "r")


@dataclass
class Preformatted:
    title: str
    text: str


@dataclass
class Section:
    title: str
    blocks: list = field(default_factory=list)
    ident: str = ""


@dataclass
class Document:
    title: str
    subtitle: str = ""
    sections: list = field(default_factory=list)


# -- HTML ---------------------------------------------------------------------------------
_CSS = """
body { font-family: "DejaVu Sans", Helvetica, Arial, sans-serif; font-size: 14px; line-height: 1.4;
       color: #111; max-width: 880px; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.1em; }
h2 { font-size: 1.3em; border-bottom: 1px solid #999; margin-top: 1.6em; }
h3 { font-size: 1.1em; margin-top: 1.2em; }
.subtitle { color: #444; margin-top: 0; }
.banner { padding: 0.7em 1em; margin: 1em 0; border-radius: 4px; font-weight: bold; }
.banner.error { background: #fde2e2; border: 2px solid #c00; color: #700; }
.banner.note { background: #fff4d6; border: 2px solid #c90; color: #640; }
.banner .detail { font-weight: normal; font-size: 0.88em; margin-top: 0.45em; }
figure { margin: 1em 0; }
figure img { width: 100%; height: auto; display: block; }
figcaption { font-size: 0.9em; color: #333; margin-top: 0.3em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
caption { caption-side: top; text-align: left; font-weight: bold; padding-bottom: 0.3em; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; vertical-align: top; }
th { background: #eee; }
td:first-child, th:first-child { text-align: left; }
td.diff { background: #ffd27f; font-weight: bold; }
td.bad { background: #f4b0b0; font-weight: bold; }
td.ok { background: #d8f0d8; }
td.muted { color: #777; }
.notes { font-size: 0.85em; color: #333; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: 0.5em; font-size: 0.8em; overflow-x: auto;
      white-space: pre-wrap; }
nav ul { columns: 2; }
@media print { body { max-width: none; } h2 { page-break-before: always; } }
"""


def _esc(s) -> str:
    return html.escape(str(s), quote=True)


def _html_block(b) -> str:
    if isinstance(b, Heading):
        lv = min(max(int(b.level), 2), 4)
        return f"<h{lv}>{_esc(b.text)}</h{lv}>"
    if isinstance(b, Paragraph):
        return f"<p>{_esc(b.text)}</p>"
    if isinstance(b, Banner):
        detail = f'<div class="detail">{_esc(b.detail)}</div>' if b.detail else ""
        return f'<div class="banner {_esc(b.kind)}" role="alert">{_esc(b.text)}{detail}</div>'
    if isinstance(b, FigureBlock):
        data = base64.b64encode(b.png).decode("ascii")
        ident = f' id="{_esc(b.ident)}"' if b.ident else ""
        w, h = (round(x * FIGURE_DPI) for x in b.size_in)
        return (f"<figure{ident}><img src=\"data:image/png;base64,{data}\" width=\"{w}\" height=\"{h}\" "
                f"alt=\"{_esc(b.caption)}\"><figcaption>{_esc(b.caption)}</figcaption></figure>")
    if isinstance(b, Table):
        ident = f' id="{_esc(b.ident)}"' if b.ident else ""
        out = [f"<table{ident}>"]
        if b.caption:
            out.append(f"<caption>{_esc(b.caption)}</caption>")
        out.append("<thead><tr>" + "".join(f"<th>{_esc(h)}</th>" for h in b.header) + "</tr></thead><tbody>")
        for i, row in enumerate(b.rows):
            cells = []
            for j, c in enumerate(row):
                mk = b.marks[i][j] if b.marks else ""
                style = ' style="text-align:left"' if b.column_align(j) == "l" and j > 0 else ""
                cls = f' class="{_esc(mk)}"' if mk else ""
                cells.append(f"<td{cls}{style}>{_esc(c)}</td>")
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table>")
        if b.notes:
            out.append(f'<p class="notes">{_esc(b.notes)}</p>')
        return "\n".join(out)
    if isinstance(b, Preformatted):
        return f"<h4>{_esc(b.title)}</h4><pre>{_esc(b.text)}</pre>"
    raise TypeError(f"unknown block {type(b).__name__}")


def render_html(doc: Document) -> str:
    """The document as one self-contained HTML page (no scripts, no external resources)."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_esc(doc.title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_esc(doc.title)}</h1>"]
    if doc.subtitle:
        parts.append(f'<p class="subtitle">{_esc(doc.subtitle)}</p>')
    for k, sec in enumerate(doc.sections):
        if k == 1:  # contents after the first-page section (which holds the banners)
            parts.append("<nav><h2>Contents</h2><ul>" + "".join(
                f'<li><a href="#{_esc(s.ident or f"s{i}")}">{_esc(s.title)}</a></li>'
                for i, s in enumerate(doc.sections)) + "</ul></nav>")
        parts.append(f'<section id="{_esc(sec.ident or f"s{k}")}"><h2>{_esc(sec.title)}</h2>')
        parts.extend(_html_block(b) for b in sec.blocks)
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)


# -- PDF ----------------------------------------------------------------------------------
_PT = 1 / 72  # inch


class _Pager:
    """Flows blocks down A4 pages of a PdfPages file; y measured from the top, inches."""

    def __init__(self, pdf: PdfPages):
        self.pdf = pdf
        self.fig = None
        self.y = 0.0
        self.page_no = 0

    @property
    def bottom(self) -> float:
        return A4_SIZE_IN[1] - _BOTTOM_IN

    def new_page(self):
        self.flush()
        self.fig = plt.figure(figsize=A4_SIZE_IN)
        self.page_no += 1
        self.fig.text(0.5, 0.35 / A4_SIZE_IN[1], str(self.page_no), ha="center", va="center", fontsize=8,
                      color="#555")
        self.y = _TOP_IN

    def flush(self):
        if self.fig is not None:
            self.pdf.savefig(self.fig)
            plt.close(self.fig)
            self.fig = None

    def need(self, height: float):
        if self.fig is None or self.y + height > self.bottom:
            self.new_page()

    def _fy(self, y: float) -> float:
        return 1.0 - y / A4_SIZE_IN[1]

    def text(self, s: str, size: float = 9.0, weight: str = "normal", family: str = "sans-serif",
             color: str = "black", x: float = _MARGIN_IN, box: dict | None = None, gap: float = 0.04):
        """Lines of text (already wrapped), flowing over pages as needed."""
        lh = size * 1.35 * _PT
        lines = s.split("\n")
        while lines:
            self.need(lh * min(len(lines), 3))
            room = max(1, int((self.bottom - self.y) / lh))
            chunk, lines = lines[:room], lines[room:]
            self.fig.text(x / A4_SIZE_IN[0], self._fy(self.y), "\n".join(chunk), ha="left", va="top",
                          fontsize=size, fontweight=weight, family=family, color=color, linespacing=1.35,
                          bbox=box)
            self.y += lh * len(chunk) + (0.12 if box else 0.0) + gap
            if lines:
                self.new_page()

    def image(self, png: bytes, size_in: tuple, caption: str):
        w, h = size_in
        cap = textwrap.fill(caption, 110)
        # what the caption takes below the image: the 0.05 in gap, then its lines (the 8 pt
        # lines of self.text; its gap after the last line may fall off the page)
        cap_h = 0.05 + (cap.count("\n") + 1) * 8 * 1.35 * _PT
        # image and caption fit on one page (0.02 in spare: text() counts whole lines in the
        # room left, and a rounding error must not push the last caption line over)
        scale = min(1.0, TEXT_WIDTH_IN / w, (self.bottom - _TOP_IN - cap_h - 0.02) / h)
        w, h = w * scale, h * scale
        self.need(h + cap_h + 0.02)
        img = mpimg.imread(io.BytesIO(png), format="png")
        x0 = _MARGIN_IN + (TEXT_WIDTH_IN - w) / 2
        ax = self.fig.add_axes([x0 / A4_SIZE_IN[0], self._fy(self.y + h), w / A4_SIZE_IN[0], h / A4_SIZE_IN[1]])
        ax.imshow(img, interpolation="none")  # the PNG itself is embedded, not resampled
        ax.set_axis_off()
        self.y += h + 0.05
        self.text(cap, size=8, color="#333", gap=0.15)


def _table_lines(t: Table) -> tuple[list[str], list[list[str]]]:
    """Column-aligned text lines of a table and the mark of every cell."""
    cols = len(t.header)
    widths = [max(len(str(t.header[j])), *(len(str(r[j])) for r in t.rows)) if t.rows else len(str(t.header[j]))
              for j in range(cols)]

    def fmt(row):
        return [str(c).ljust(widths[j]) if t.column_align(j) == "l" else str(c).rjust(widths[j])
                for j, c in enumerate(row)]

    return [fmt(t.header)] + [fmt(r) for r in t.rows], widths


_MARK_COLOR = {"diff": "#ffd27f", "bad": "#f4b0b0", "ok": "#d8f0d8", "muted": None}


def _pdf_table(pg: _Pager, t: Table):
    lines, widths = _table_lines(t)
    total = sum(widths) + 2 * (len(widths) - 1)
    size = min(8.0, TEXT_WIDTH_IN / (total * 0.6 * _PT)) if total else 8.0  # monospace advance ~0.6 em
    size = max(size, 5.0)
    cw = 0.6 * size * _PT  # inch per character
    lh = size * 1.5 * _PT
    if t.caption:
        pg.text(textwrap.fill(t.caption, 100), size=9, weight="bold", gap=0.05)
    for i, cells in enumerate(lines):
        pg.need(lh)
        x = _MARGIN_IN
        for j, c in enumerate(cells):
            mk = "" if i == 0 or not t.marks else t.marks[i - 1][j]
            color = _MARK_COLOR.get(mk)
            box = dict(boxstyle="square,pad=0.1", fc=color, ec="none") if color else None
            pg.fig.text(x / A4_SIZE_IN[0], pg._fy(pg.y), c, ha="left", va="top", family="monospace",
                        fontsize=size, fontweight="bold" if i == 0 or mk in ("diff", "bad") else "normal",
                        color="#777" if mk == "muted" else "black", bbox=box)
            x += (widths[j] + 2) * cw
        pg.y += lh
        if i == 0:
            pg.fig.add_artist(plt.Line2D([_MARGIN_IN / A4_SIZE_IN[0], (_MARGIN_IN + total * cw) / A4_SIZE_IN[0]],
                                         [pg._fy(pg.y - 0.02)] * 2, color="#555", lw=0.6))
    pg.y += 0.08
    if t.notes:
        pg.text(textwrap.fill(t.notes, 120), size=7.5, color="#333", gap=0.12)


def render_pdf(doc: Document, path: Path) -> Path:
    """Write the document as an A4 PDF to ``path`` (via a temporary file, then renamed)."""
    from testbed.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp, PdfPages(tmp, metadata={"Title": doc.title,
                                                           "Creator": "testbed report"}) as pdf:
        pg = _Pager(pdf)
        pg.new_page()
        pg.text(doc.title, size=16, weight="bold", gap=0.08)
        if doc.subtitle:
            pg.text(textwrap.fill(doc.subtitle, 95), size=9.5, color="#444", gap=0.15)
        for k, sec in enumerate(doc.sections):
            if k > 0:
                pg.new_page()
            pg.text(sec.title, size=13, weight="bold", gap=0.12)
            for i, b in enumerate(sec.blocks):
                if isinstance(b, Heading) and i + 1 < len(sec.blocks):
                    pg.need(0.45 + _min_height(sec.blocks[i + 1]))  # keep a heading with what follows
                _pdf_block(pg, b)
        pg.flush()
    return path


def _min_height(b) -> float:
    """Height (inches) a block needs on the page it starts on: all of a figure, a table's start."""
    if isinstance(b, FigureBlock):
        w, h = b.size_in
        scale = min(1.0, TEXT_WIDTH_IN / w, (A4_SIZE_IN[1] - _TOP_IN - _BOTTOM_IN - 0.5) / h)
        return h * scale + 0.4
    if isinstance(b, Table):
        return 0.25 + 4 * 8 * 1.5 * _PT
    return 0.4


def _pdf_block(pg: _Pager, b):
    if isinstance(b, Heading):
        pg.need(0.6)
        pg.y += 0.08
        pg.text(b.text, size=11 if b.level <= 3 else 10, weight="bold", gap=0.08)
    elif isinstance(b, Paragraph):
        pg.text(textwrap.fill(b.text, 105), size=9, gap=0.1)
    elif isinstance(b, Banner):
        color = {"error": ("#fde2e2", "#cc0000", "#770000"), "note": ("#fff4d6", "#cc9900", "#664400")}[
            b.kind if b.kind in ("error", "note") else "error"]
        pg.text(textwrap.fill(b.text, 80), size=10.5, weight="bold", color=color[2], x=_MARGIN_IN + 0.1,
                box=dict(boxstyle="round,pad=0.5", fc=color[0], ec=color[1], lw=2), gap=0.2 if not b.detail else 0.1)
        if b.detail:
            # the notes in normal weight under the box, so the headline reads at a glance
            pg.text(textwrap.fill(b.detail, 118), size=8, color=color[2], x=_MARGIN_IN + 0.1, gap=0.2)
    elif isinstance(b, FigureBlock):
        pg.image(b.png, b.size_in, b.caption)
    elif isinstance(b, Table):
        _pdf_table(pg, b)
    elif isinstance(b, Preformatted):
        pg.text(b.title, size=9.5, weight="bold", gap=0.04)
        wrapped = "\n".join(textwrap.fill(line, 110, subsequent_indent="    ", drop_whitespace=False) or ""
                            for line in b.text.expandtabs(4).splitlines())
        pg.text(wrapped, size=7, family="monospace", gap=0.15)
    else:
        raise TypeError(f"unknown block {type(b).__name__}")
