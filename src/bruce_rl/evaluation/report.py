"""``bruce-rl report DIR``: one self-contained HTML page (tables, plots as base64 PNG, videos as
base64 MP4) of an evaluation folder (``results.json``) or of a training run (``runs/NAME``: the
stages' status and training curves, and every evaluation found below it).

Nothing is fetched when the page is opened: no scripts or styles from elsewhere. A small inline
script marks ``<body data-images-ok="decoded/total">`` once the images are decoded, which the
test reads back from headless Chromium.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
from pathlib import Path

from bruce_rl.files import UserError, atomic_write

_STYLE = """body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;font-size:0.9em}
th{background:#eee}img,video{max-width:100%;margin:0.3em 0}h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.5em}
.note{color:#555;font-size:0.9em}"""

_CHECK = """<script>
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++;
  document.body.setAttribute('data-images-ok', ok + '/' + imgs.length);
});
</script>"""


def _inline(text: str) -> str:
    """Markdown inline -> HTML: escape, then **bold** and `code`."""
    import re

    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", t)


def markdown_to_html(md: str) -> str:
    """The subset ``suite.markdown`` writes: headings, pipe tables, bullets, paragraphs."""
    out, table, items = [], [], []

    def flush():
        if table:
            rows = [r for r in table if not set(r.replace("|", "").strip()) <= set("-: ")]
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
            out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in cells[0]) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in cells[1:])
                       + "</table>")
            table.clear()
        if items:
            out.append("<ul>" + "".join(f"<li class=note>{_inline(i)}</li>" for i in items) + "</ul>")
            items.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        if line.startswith("* "):
            items.append(line[2:])
            continue
        flush()
        if line.startswith("## "):
            out.append(f"<h2>{_inline(line[3:])}</h2>")
        elif line.startswith("# "):
            out.append(f"<h1>{_inline(line[2:])}</h1>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    return "\n".join(out)


def _img(data: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _video(data: bytes, name: str) -> str:
    return (f'<p class=note>{html.escape(name)}</p><video controls muted preload="metadata" '
            f'src="data:video/mp4;base64,{base64.b64encode(data).decode()}"></video>')


def _eval_section(folder: Path, root: Path) -> str:
    from bruce_rl.evaluation.suite import markdown

    results = json.loads((folder / "results.json").read_text())
    parts = [f"<p class=note>folder: {html.escape(str(folder.relative_to(root)) if folder != root else '.')}</p>",
             markdown_to_html(markdown(results))]
    for name in results.get("figures", []):
        if (folder / name).is_file():
            parts.append(_img((folder / name).read_bytes(), name))
    for name in results.get("videos", []):
        if (folder / name).is_file():
            parts.append(_video((folder / name).read_bytes(), name))
    return "\n".join(parts)


def _curves(metrics_csv: Path, stage: str) -> str:
    """Training curves of one stage (the run's ``curves.png``, drawn from ``metrics.csv`` as it
    stands) and its last row."""
    from bruce_rl.training import curves

    with metrics_csv.open() as f:
        rows = list(csv.DictReader(f))
    if not rows or "env_steps" not in rows[0]:
        return ""
    buf = io.BytesIO()
    curves.draw(curves.as_floats(rows), stage, buf, format="png", dpi=100, bbox_inches="tight")
    last = rows[-1]
    keys = [k for k in ("env_steps", "wall_s", "survival", "mean_episode_length", "falls") if k in last]
    table = ("<table><tr>" + "".join(f"<th>{k}</th>" for k in keys) + "</tr><tr>"
             + "".join(f"<td>{html.escape(str(last[k]))}</td>" for k in keys) + "</tr></table>")
    return table + _img(buf.getvalue(), f"{stage} training curves")


def build_html(folder: Path) -> str:
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder} is not a folder: give an eval folder (with results.json) or a run folder (runs/NAME)")
    sections = []
    title = f"bruce-rl report: {folder.name}"
    progress = folder / "progress.json"
    if progress.is_file():
        stages = json.loads(progress.read_text()).get("stages", {})
        sections.append("<h1>Training run " + html.escape(folder.name) + "</h1><table><tr><th>stage</th><th>status</th></tr>"
                        + "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v.get('status')))}</td></tr>"
                                  for k, v in stages.items()) + "</table>")
        for stage in stages:
            m = folder / stage / "metrics.csv"
            if m.is_file():
                sections.append(f"<h2>Stage {html.escape(stage)}</h2>" + _curves(m, stage))
    evals = sorted({p.parent for p in folder.rglob("results.json")})
    for e in evals:
        sections.append(_eval_section(e, folder))
    if not sections:
        raise UserError(f"{folder} holds no results.json and no progress.json: run `bruce-rl eval --out {folder}` first")
    return (f"<!doctype html><html><head><meta charset=utf-8><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head><body>\n" + "\n".join(sections) + f"\n{_CHECK}</body></html>\n")


def write_report(folder: Path, output: Path | None = None) -> Path:
    output = output or Path(folder) / "report.html"
    atomic_write(output, build_html(folder))
    return output
