"""The page of a design study: ``study.html``, self-contained (plots as PNG data URIs, the
sortable table's few lines of script inline; nothing is fetched).

One plot per case: porosity against the mean effective pore diameter of every porous body of
every design, one colour per architecture; then the designs that were refused or failed with
their reasons, and the whole results table, sorted by clicking a column's header.
"""

from __future__ import annotations

import html
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..atomic import write_text_atomic
from .report import png_uri

#: columns the page's table leaves out (long text; the CSV and Parquet tables have them)
HIDDEN = ("input_sha256", "warnings")
#: markers per body, so the two bodies of a design are told apart
_MARKERS = {"a": "o", "b": "s"}
#: text cells longer than this are cut in the page's table (the whole text as a tooltip)
MAX_CELL_CHARS = 48

_SORT_JS = """
document.querySelectorAll('table.sortable th').forEach((th, col) => {
  th.addEventListener('click', () => {
    const body = th.closest('table').tBodies[0];
    const asc = th.dataset.dir !== 'asc';
    th.closest('tr').querySelectorAll('th').forEach(h => delete h.dataset.dir);
    th.dataset.dir = asc ? 'asc' : 'desc';
    const key = tr => tr.cells[col].dataset.v ?? tr.cells[col].textContent;
    const num = s => s === '' ? NaN : Number(s);
    const rows = Array.from(body.rows).sort((x, y) => {
      const a = key(x), b = key(y), na = num(a), nb = num(b);
      const c = !isNaN(na) && !isNaN(nb) ? na - nb : isNaN(na) - isNaN(nb) || a.localeCompare(b);
      return asc ? c : -c;
    });
    rows.forEach(r => body.appendChild(r));
  });
});
"""


def bodies_of(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The body names that have result columns (``a``, ``b``)."""
    names = {c.split(".", 1)[0] for r in rows for c in r if c.endswith(".architecture")}
    return sorted(names)


def points(rows: Sequence[dict[str, Any]], case: str) -> dict[str, list[tuple]]:
    """(mean pore diameter mm, porosity %, body) of each porous body of ``case``'s designs
    that produced a result, by architecture."""
    out: dict[str, list[tuple]] = {}
    for r in rows:
        if r.get("case") != case or r.get("outcome") != "ok":
            continue
        for b in bodies_of([r]):
            d, p = r.get(f"{b}.pore_diameter_mean_mm"), r.get(f"{b}.porosity")
            if d is None or p is None:
                continue
            out.setdefault(r[f"{b}.architecture"], []).append((d, 100.0 * p, b))
    return out


def porosity_plot_png(rows: Sequence[dict[str, Any]]) -> bytes | None:
    """Porosity vs mean pore diameter, a panel per case, a colour per architecture; None
    when no design has a porous body."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in rows))
    per_case = {c: points(rows, c) for c in cases}
    cases = [c for c in cases if per_case[c]]
    if not cases:
        return None
    archs = sorted({a for pts in per_case.values() for a in pts})
    colours = {a: plt.get_cmap("tab10")(i % 10) for i, a in enumerate(archs)}
    ncol = min(len(cases), 3)
    nrow = -(-len(cases) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol + 1.6, 3.6 * nrow), dpi=100,
                             squeeze=False, layout="constrained")  # fmt: skip
    for ax, case in zip(axes.flat, cases, strict=False):
        for arch, pts in sorted(per_case[case].items()):
            for body in sorted({p[2] for p in pts}):
                xs = [p[0] for p in pts if p[2] == body]
                ys = [p[1] for p in pts if p[2] == body]
                ax.scatter(
                    xs, ys, color=colours[arch], marker=_MARKERS.get(body, "^"),
                    edgecolors="k", linewidths=0.4,
                )  # fmt: skip
        ax.set_title(case)
        ax.set_xlabel("mean effective pore diameter (mm)")
        ax.set_ylabel("porosity (%)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(cases) :]:
        ax.set_visible(False)
    handles = [
        plt.Line2D([], [], color=colours[a], marker="o", linestyle="", markeredgecolor="k",
                   markeredgewidth=0.4, label=a)
        for a in archs
    ]  # fmt: skip
    fig.legend(handles=handles, loc="outside right center", fontsize=8, title="architecture")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _cell(v: Any) -> str:
    """A table cell; numbers carry their exact value for sorting."""
    if v is None:
        return "<td></td>"
    if isinstance(v, bool):
        return f"<td>{'yes' if v else 'NO'}</td>"
    if isinstance(v, int | float):
        shown = f"{v:,}" if isinstance(v, int) else f"{v:.4g}"
        return f'<td class="n" data-v="{v!r}">{shown}</td>'
    text = str(v)
    if len(text) > MAX_CELL_CHARS:
        cut = html.escape(text[: MAX_CELL_CHARS - 1]) + "…"
        return f'<td title="{html.escape(text)}" data-v="{html.escape(text)}">{cut}</td>'
    return f"<td>{html.escape(text)}</td>"


def table_html(rows: Sequence[dict[str, Any]], cols: Sequence[str]) -> str:
    """The results as a sortable HTML table, the design linking to its own report."""
    shown = [c for c in cols if c not in HIDDEN]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in shown)
    body = []
    for r in rows:
        cells = []
        for c in shown:
            if c == "design" and r.get("outcome") == "ok" and r.get("folder"):
                href = html.escape(f"{r['folder']}/report.html")
                cells.append(f'<td><a href="{href}">{html.escape(str(r[c]))}</a></td>')
            else:
                cells.append(_cell(r.get(c)))
        body.append(f'<tr class="{html.escape(str(r.get("outcome")))}">{"".join(cells)}</tr>')
    return (
        f'<table class="sortable"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table>"
    )


def write_study_html(
    path: str | Path, rows: Sequence[dict[str, Any]], cols: Sequence[str], *, title: str
) -> None:
    """Write the study's page (see the module docstring) to ``path``, atomically."""
    n = {k: sum(r.get("outcome") == k for r in rows) for k in ("ok", "refused", "error")}
    png = porosity_plot_png(rows)
    plot = (
        f'<figure><img src="{png_uri(png)}" alt="porosity vs pore diameter">'
        "<figcaption>Porosity (Eq. A3, flanges excluded) against the mean effective pore "
        "diameter (equal-volume sphere), per case; one colour per architecture, ● body a, "
        "■ body b.</figcaption></figure>"
        if png
        else "<p>No design has a porous body to plot.</p>"
    )
    failed = "".join(
        f"<li><b>{html.escape(str(r['case']))}/{html.escape(str(r['design']))}</b> "
        f"{html.escape(r['outcome'])}: {html.escape(str(r.get('reason')))}</li>"
        for r in rows
        if r.get("outcome") != "ok"
    )
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bonescaffold study: {html.escape(title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; font-size: 0.85em; }}
td, th {{ border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; white-space: nowrap; }}
td.n {{ text-align: right; }}
th {{ background: #f2f2f2; cursor: pointer; position: sticky; top: 0; }}
th[data-dir=asc]::after {{ content: " ▲"; }} th[data-dir=desc]::after {{ content: " ▼"; }}
tr.refused td {{ background: #fff6e0; }} tr.error td {{ background: #fde8e8; }}
img {{ max-width: 100%; border: 1px solid #ddd; }} figcaption {{ font-size: 0.85em; }}
.scroll {{ overflow: auto; max-height: 80vh; }}
</style></head><body>
<h1>bonescaffold design study: {html.escape(title)}</h1>
<p>{len(rows)} designs: {n["ok"]} ok, {n["refused"]} refused, {n["error"]} errors. Units: mm;
porosity and interconnectivity 0..1 in the table. Click a column's header to sort.</p>
{plot}
{f"<h2>Refused or failed</h2><ul>{failed}</ul>" if failed else ""}
<h2>Designs</h2><div class="scroll">{table_html(rows, cols)}</div>
<script>{_SORT_JS}</script>
</body></html>
"""
    write_text_atomic(path, page)
