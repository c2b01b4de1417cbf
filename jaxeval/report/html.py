"""``report.html``: one self-contained page (no network, no external files needed to view it).

Figures are embedded as base64 PNG, each followed by the table of numbers behind it (its CSV); every
table sorts by clicking a header (a few lines of own JavaScript, numeric-aware); the protocol card of
the report and of every run is shown; each model links to its worst objects (highest cd), and each of
those to its scene's picture (embedded, and as a file under ``figures/scenes/``).
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np
import pandas as pd

SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function (table) {
  table.querySelectorAll('th').forEach(function (th, col) {
    th.addEventListener('click', function () {
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      var asc = th.getAttribute('data-order') !== 'asc';
      table.querySelectorAll('th').forEach(function (h) { h.removeAttribute('data-order'); });
      th.setAttribute('data-order', asc ? 'asc' : 'desc');
      function key(r) {
        var t = r.cells[col] ? r.cells[col].getAttribute('data-v') || r.cells[col].textContent : '';
        var x = parseFloat(t);
        return isNaN(x) ? t.toLowerCase() : x;
      }
      rows.sort(function (a, b) {
        var x = key(a), y = key(b);
        if (typeof x !== typeof y) { x = String(x); y = String(y); }
        return (x < y ? -1 : x > y ? 1 : 0) * (asc ? 1 : -1);
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""

CSS = """
body { font-family: sans-serif; margin: 1.5em; max-width: 1400px; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 12px; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: left; }
th { background: #eee; cursor: pointer; user-select: none; }
th[data-order=asc]::after { content: ' \\25B2'; } th[data-order=desc]::after { content: ' \\25BC'; }
figure { margin: 1em 0; } img { max-width: 100%; }
pre { background: #f6f6f6; padding: 0.5em; overflow-x: auto; font-size: 11px; }
"""


def _cell(v) -> tuple[str, str]:
    """(display text, sort value) of one table value."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "", ""
    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}", repr(float(v))
    if isinstance(v, (list, tuple, np.ndarray)):
        return html.escape(json.dumps(list(np.asarray(v).tolist()))[:80]), ""
    return html.escape(str(v)), html.escape(str(v))


def table_html(df: pd.DataFrame, table_id: str, links: dict[int, str] | None = None, max_rows: int = 2000) -> str:
    """A sortable table; ``links``: column position -> "#anchor-prefix" (cell text appended) for links."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = []
    for row in df.head(max_rows).itertuples(index=False):
        cells = []
        for j, v in enumerate(row):
            text, key = _cell(v)
            if links and j in links and text:
                text = f'<a href="{links[j]}{_anchor(str(v))}">{text}</a>'
            cells.append(f'<td data-v="{key}">{text}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = f"<p>{len(df) - max_rows} more rows in the CSV.</p>" if len(df) > max_rows else ""
    return (f'<table class="sortable" id="{table_id}"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table>{more}')


def scene_key(run, dataset, scene_id) -> str:
    """The text naming one run's scene picture (the worst-object table links on it)."""
    return f"{run}:{dataset}:{scene_id}"


def _anchor(s: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in s)


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" alt="{html.escape(alt)}">'


def write_html(out: str | Path, title: str, verdict_table: pd.DataFrame, figures: dict[str, dict],
               card: dict, run_cards: dict[str, dict], worst: pd.DataFrame | None = None,
               scene_pictures: dict[tuple, Path] | None = None, long_table: pd.DataFrame | None = None) -> Path:
    """Write ``out/report.html``; returns its path.

    verdict_table: human cells; figures: name -> {png, csv}; card: the report's protocol card;
    run_cards: run -> protocol.json; worst: rows (point, model, dataset, scene_id, object_id, cd_mm, ...);
    scene_pictures: (run, dataset, scene_id) -> PNG under ``out/figures/scenes/``."""
    out = Path(out)
    parts = [(f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
              f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>")]
    parts.append("<nav><a href='#verdicts'>verdicts</a> | <a href='#figures'>figures</a> | "
                 "<a href='#worst'>worst objects</a> | <a href='#protocol'>protocol</a></nav>")
    parts.append("<h2 id='verdicts'>Verdicts (D1-D5) across the sweep</h2>")
    model_col = list(verdict_table.columns).index("model") if "model" in verdict_table else None
    parts.append(table_html(verdict_table, "verdict-table", links={model_col: "#worst-"} if model_col is not None else None))
    parts.append("<h2 id='figures'>Figures</h2>")
    for name, f in figures.items():
        parts.append(f"<figure id='fig-{_anchor(name)}'><figcaption><b>{html.escape(name)}</b> "
                     f"(<a href='figures/{html.escape(name)}.pdf'>PDF</a>, <a href='figures/{html.escape(name)}.csv'>CSV</a>)"
                     f"</figcaption>{_img(f['png'], name)}</figure>")
        data = pd.read_csv(f["csv"])
        parts.append(table_html(data, f"data-{_anchor(name)}"))
    parts.append("<h2 id='worst'>Worst objects per model (highest cd)</h2>")
    if worst is not None and len(worst):
        for model, g in worst.groupby("model", sort=True):
            parts.append(f"<h3 id='worst-{_anchor(str(model))}'>{html.escape(str(model))}</h3>")
            cols = [c for c in g.columns if c != "_picture"]
            parts.append(table_html(g[cols], f"worst-table-{_anchor(str(model))}",
                                    links={cols.index("scene_picture"): "#scene-"} if "scene_picture" in cols else None))
    else:
        parts.append("<p>No scored objects.</p>")
    if scene_pictures:
        parts.append("<h2>Scene pictures</h2>")
        for (run, ds, sid), path in scene_pictures.items():
            rel = Path(path).relative_to(out)
            parts.append(f"<figure id='scene-{_anchor(scene_key(run, ds, sid))}'><figcaption>{html.escape(str(run))}: "
                         f"{html.escape(str(ds))} {html.escape(str(sid))} (<a href='{html.escape(str(rel))}'>file</a>)"
                         f"</figcaption>{_img(path, str(sid))}</figure>")
    parts.append("<h2 id='protocol'>Protocol card</h2>")
    parts.append(f"<pre>{html.escape(json.dumps(card, indent=2, default=str))}</pre>")
    for run, c in run_cards.items():
        parts.append(f"<details><summary>run {html.escape(run)}</summary>"
                     f"<pre>{html.escape(json.dumps(c, indent=2, default=str))}</pre></details>")
    if long_table is not None:
        parts.append(f"<p>The combined table: <a href='objects.parquet'>objects.parquet</a> "
                     f"({len(long_table)} rows; also objects.csv).</p>")
    parts.append(f"<script>{SORT_JS}</script></body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts))
    return path
