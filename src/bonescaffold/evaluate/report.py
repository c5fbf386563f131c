"""The design report: ``report.json`` (a stable schema) and a self-contained ``report.html``.

JSON schema (per body under ``bodies``): ``volume_mm3``, ``porosity`` (Eq. A3 from the written
meshes, the flanges' kept-solid part excluded), ``porosity_field`` (the same from the level
sets' samples: the cross-check), ``islands_mm3`` (fill left out to keep one piece),
``pore_diameter_mm``
{mean, median, p10, p90, histogram}, ``inscribed_diameter_mm`` (same keys),
``pore_diameter_whole_cells_mm`` (the mean effective diameter of the pores of the cells wholly
inside the body, what a pore-diameter target meets; null when no cell is whole),
``interconnectivity``, ``closed_pores``, ``specific_surface_mm-1``, ``min_thickness_mm``
(1st percentile, more than one median thickness inside the scaffold),
``min_thickness_at_surface_mm`` (the same with the wedges at its cut surface),
``median_thickness_mm``,
``insertion_max_overlap_mm3``, ``printability`` (the checker's keys), ``triangles``,
``edge_length_mm``; top level: ``order``, ``timings_s`` (per stage), ``warnings``.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from ..atomic import write_text_atomic


def png_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def histogram_png(values_by_body: dict[str, np.ndarray], xlabel: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.2), dpi=100)
    for name, v in values_by_body.items():
        if len(v):
            ax.hist(v, bins=20, alpha=0.6, label=f"body {name} (n={len(v)})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("pores")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    else:  # (a legend of nothing is a warning on stderr)
        ax.text(0.5, 0.5, "no pores", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _table(rows: list[tuple], head: tuple) -> str:
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{th}</tr>{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def write_report(
    out: Path,
    doc: dict,
    *,
    images: dict[str, bytes],
    params: dict,
) -> None:
    """Write ``report.json`` and ``report.html`` (images embedded as data URIs)."""
    out = Path(out)
    write_text_atomic(out / "report.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    bodies = doc["bodies"]
    rows = []
    for name, b in bodies.items():
        pd = b.get("pore_diameter_mm") or {}
        rows.append(
            (
                name,
                f"{b['volume_mm3']:.0f}",
                f"{100 * b['porosity']:.1f} %" if b.get("porosity") is not None else "-",
                f"{100 * b['porosity_field']:.1f} %"
                if b.get("porosity_field") is not None
                else "-",
                f"{pd.get('mean', float('nan')):.2f}" if pd.get("n") else "-",
                f"{b['pore_diameter_whole_cells_mm']:.2f}"
                if b.get("pore_diameter_whole_cells_mm") is not None
                else "-",
                f"{100 * b['interconnectivity']:.1f} %"
                if b.get("interconnectivity") is not None
                else "-",
                f"{b['insertion_max_overlap_mm3']:.3f}",
                f"{b['triangles']:,}",
                "pass" if b["printability"]["printable"] else "FAIL",
            )
        )
    summary = _table(
        rows,
        ("body", "volume mm³", "porosity (meshes)", "porosity (field)", "mean pore Ø mm",
         "mean pore Ø, whole cells mm", "interconnected",
         "max insertion overlap mm³", "triangles", "printability"),
    )  # fmt: skip
    checks = []
    for stem, rep in doc.get("meshes", {}).items():
        checks.append(
            (
                stem,
                rep["closed"],
                rep["oriented"],
                rep["non_manifold_edges"],
                rep["non_manifold_vertices"],
                rep["degenerate_faces"],
                rep["duplicate_faces"],
                rep["self_intersecting_faces"],
                rep["shells"],
                f"{rep['edge_length_mm']['min']:.4g}",
                "pass" if rep["printable"] else "FAIL",
            )
        )
    check_table = _table(
        checks,
        ("mesh", "closed", "oriented", "non-manifold edges", "non-manifold vertices",
         "degenerate", "duplicate", "self-intersecting", "shells", "min edge mm", "verdict"),
    )  # fmt: skip
    param_table = _table([(k, _fmt(v)) for k, v in params.items()], ("parameter", "value"))
    timing_table = _table(
        [(k, f"{v:.2f}") for k, v in doc.get("timings_s", {}).items()], ("stage", "s")
    )
    figs = "".join(
        f'<figure><img src="{png_uri(data)}" alt="{html.escape(title)}">'
        f"<figcaption>{html.escape(title)}</figcaption></figure>"
        for title, data in images.items()
    )
    warnings = "".join(f"<li>{html.escape(w)}</li>" for w in doc.get("warnings", []))
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bonescaffold report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 1200px; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }}
th {{ background: #f2f2f2; }} td:first-child {{ text-align: left; }}
figure {{ display: inline-block; margin: 0.5em; vertical-align: top; }}
img {{ max-width: 560px; border: 1px solid #ddd; }} figcaption {{ font-size: 0.85em; }}
.warn {{ color: #a33; }}
</style></head><body>
<h1>bonescaffold design report</h1>
<p>Insertion order: {html.escape(" then ".join(doc.get("order", [])))}. Units: mm.</p>
<h2>Summary</h2>{summary}
<p>Porosity is Eq. A3, (V<sub>solid</sub> − V<sub>porous</sub>) / V<sub>solid</sub>, the flanges'
kept-solid part excluded: <em>meshes</em> from the volumes of the meshes as written (the
headline), <em>field</em> from the level sets' samples (a cross-check).</p>
{f'<h2 class="warn">Warnings</h2><ul class="warn">{warnings}</ul>' if warnings else ""}
<h2>Views, sections and pores</h2>{figs}
<h2>Printability (our checker, every mesh written)</h2>{check_table}
<h2>Parameters</h2>{param_table}
<h2>Timings</h2>{timing_table}
</body></html>
"""
    write_text_atomic(out / "report.html", page)
