"""Self-contained HTML reports that open from file:// with no network: a subject's page
(3D view, photo overlays, calibration, stage times and counts, evaluation) and a batch's
summary page (a table of subjects with thumbnails, each linking to its page).

Everything a page shows is inside it: pictures as base64 JPEG, the scene as JSON, three.js
and the viewer as one inline module script (`inline.three_script`). Numbers come from the
report dictionaries as report.json holds them (`io.jsonable`), so a page can be built from
a live result or from the files a run wrote.
"""
from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..io import write_text
from .inline import three_script

if TYPE_CHECKING:  # the overlays are drawn with Open3D's ray casts; a batch page needs none
    from .overlay import Overlay

THUMBNAIL_SIDE = 200


@dataclass(frozen=True)
class Table:
    """A captioned table of `rows`, each a tuple of cells (the first row the header when `header`)."""
    caption: str
    rows: tuple[tuple, ...]
    header: bool = False


@dataclass(frozen=True)
class Picture:
    """A captioned picture: `jpeg` bytes."""
    caption: str
    jpeg: bytes


@dataclass(frozen=True)
class SubjectPage:
    """A subject's page: `scene` for the 3D view (`scene.scene_data`, None: no view),
    `overlays` of the photos, `tables` and `pictures` in order of appearance."""
    title: str
    summary: str = ""
    scene: dict | None = None
    overlays: tuple[Overlay, ...] = ()
    tables: tuple[Table, ...] = ()
    pictures: tuple[Picture, ...] = ()


@dataclass(frozen=True)
class BatchRow:
    """One subject of a batch: `name`, `href` its page relative to the summary page,
    `thumbnail` (h, w, 3) RGB (uint8 or float in [0, 1]), `figures` column -> value."""
    name: str
    href: str
    thumbnail: np.ndarray = field(repr=False)
    figures: dict = field(default_factory=dict)


def subject_html(page: SubjectPage) -> str:
    """The page as one HTML document."""
    body = [f"<h1>{_text(page.title)}</h1>"]
    if page.summary:
        body.append(f'<p class="summary">{_text(page.summary)}</p>')
    if page.scene is not None:
        body.append(_viewer_section(page.scene))
    if page.overlays:
        figures = "".join(
            f'<figure><img alt="{_text(o.view)}" width="{o.size[0]}" height="{o.size[1]}" src="{_data_url(o.jpeg)}">'
            f"<figcaption>{_text(o.view)}: S1 re-projection RMS {_number(o.rms_px)} px</figcaption></figure>"
            for o in page.overlays)
        body.append('<section id="photos"><h2>Photos</h2><p class="legend"><span class="outline">outline</span> of the '
                    'model and <span class="reprojected">S1 re-projected</span> with the calibrated cameras; '
                    f'<span class="measured">S1 measured</span>.</p><div class="grid">{figures}</div></section>')
    for table in page.tables:
        body.append(_table(table))
    for picture in page.pictures:
        body.append(f'<figure class="wide"><img alt="{_text(picture.caption)}" src="{_data_url(picture.jpeg)}">'
                    f"<figcaption>{_text(picture.caption)}</figcaption></figure>")
    scripts = ""
    if page.scene is not None:
        scene = json.dumps(page.scene, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
        viewer = resources.files(__package__).joinpath("viewer.js").read_text(encoding="utf-8")
        scripts = (f'<script type="application/json" id="o3dface-scene">{scene}</script>\n'
                   f'<script type="module">\n{three_script()}\n{viewer}</script>')
    return _document(page.title, "\n".join(body), scripts, "loading" if page.scene is not None else "static")


def write_subject_report(path: str | Path, page: SubjectPage, protect=()) -> Path:
    """Write `page` as a self-contained HTML file, atomically."""
    return write_text(path, subject_html(page), protect)


def batch_html(rows: list[BatchRow], title: str = "o3dface batch") -> str:
    """A batch's summary: one table row per subject with its thumbnail and figures, the
    thumbnail and the name linking to the subject's page."""
    columns = list(dict.fromkeys(key for row in rows for key in row.figures))
    header = "".join(f"<th>{_text(c)}</th>" for c in ["", "subject", *columns])
    lines = []
    for row in rows:
        href = html.escape(row.href, quote=True)
        cells = "".join(f"<td>{_cell(row.figures.get(c, ''))}</td>" for c in columns)
        lines.append(f'<tr><td><a href="{href}"><img alt="{_text(row.name)}" src="{_data_url(jpeg(row.thumbnail, THUMBNAIL_SIDE))}">'
                     f'</a></td><td><a href="{href}">{_text(row.name)}</a></td>{cells}</tr>')
    table = f'<table class="batch"><thead><tr>{header}</tr></thead><tbody>{"".join(lines)}</tbody></table>'
    return _document(title, f"<h1>{_text(title)}</h1>\n<p class=\"summary\">{len(rows)} subjects</p>\n{table}", "", "static")


def write_batch_report(path: str | Path, rows: list[BatchRow], title: str = "o3dface batch", protect=()) -> Path:
    """Write the batch summary page, atomically."""
    return write_text(path, batch_html(rows, title), protect)


# ---------------------------------------------------------------- pieces
_STYLE = """
body{font:15px/1.45 system-ui,sans-serif;margin:24px auto;max-width:1100px;padding:0 16px;color:#222;background:#fff}
h1{font-size:24px;margin:0 0 4px}h2{font-size:18px;margin:28px 0 8px}.summary{color:#555;margin:0 0 16px}
canvas#view3d{width:100%;height:560px;display:block;border:1px solid #ddd;border-radius:4px;touch-action:none}
.layers{margin:6px 0}.layers label{margin-right:18px}
.grid{display:flex;flex-wrap:wrap;gap:10px}.grid figure{flex:0 1 calc(33.33% - 7px)}.grid img{width:100%}
figure{margin:0}figure img{display:block;max-width:100%;height:auto}
figcaption{font-size:13px;color:#555}figure.wide{margin:16px 0}
table{border-collapse:collapse;margin:4px 0 12px}td,th{border-bottom:1px solid #e4e4e4;padding:3px 12px 3px 0;text-align:left;vertical-align:middle}
td.num{text-align:right;font-variant-numeric:tabular-nums}caption{text-align:left;font-weight:600;padding:0 0 4px}
.batch img{max-height:120px}.outline{color:#3cb43c}.reprojected{color:#eb2828}.measured{color:#b8a000}
#errors{color:#b00;white-space:pre-wrap}
.swatch{display:inline-block;width:10px;height:10px;margin-right:4px}.swatch.s1{background:#e62828}
.swatch.s2{background:#2878e6}.swatch.cameras{border:1px solid #202020;width:8px;height:8px}
"""

# Runs first: any error or console.error on the page is shown in #errors and marks the
# page, so a reader (or a headless browser test) sees it.
_ERROR_CAPTURE = """(() => {
  const root = document.documentElement;
  const fail = (message) => {
    root.dataset.viewer = "error";
    root.dataset.errors = (root.dataset.errors || "") + message + "\\n";
    const box = document.getElementById("errors");
    if (box) { box.hidden = false; box.textContent = root.dataset.errors; }
  };
  window.addEventListener("error", (event) => fail(String(event.message || event.error)));
  window.addEventListener("unhandledrejection", (event) => fail(String(event.reason)));
  const original = console.error.bind(console);
  console.error = (...args) => { fail(args.map(String).join(" ")); original(...args); };
})();"""


def _document(title: str, body: str, scripts: str, state: str) -> str:
    return (f'<!doctype html>\n<html lang="en" data-viewer="{state}">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<title>{_text(title)}</title>\n'
            f"<style>{_STYLE}</style>\n<script>{_ERROR_CAPTURE}</script>\n</head>\n<body>\n{body}\n"
            f'<pre id="errors" hidden></pre>\n{scripts}\n</body>\n</html>\n')


def _viewer_section(scene: dict) -> str:
    boxes = [(key, label) for key, label in (("s1", "S1 points"), ("s2", "S2 points"), ("cameras", "cameras"))
             if (key if key != "cameras" else "frusta") in scene]
    layers = "".join(f'<label><input type="checkbox" data-layer="{key}" checked> <span class="swatch {key}"></span>'
                     f"{label}</label>" for key, label in boxes)
    return ('<section id="model"><h2>Model</h2><canvas id="view3d"></canvas>'
            f'<div class="layers">{layers}<span class="summary">drag to orbit, wheel to zoom, right-drag to pan</span></div>'
            "</section>")


def _table(table: Table) -> str:
    rows = list(table.rows)
    head = ""
    if table.header and rows:
        head = "<thead><tr>" + "".join(f"<th>{_text(c)}</th>" for c in rows.pop(0)) + "</tr></thead>"
    body = "".join("<tr>" + "".join(_cell_tag(c) for c in row) + "</tr>" for row in rows)
    return f"<table><caption>{_text(table.caption)}</caption>{head}<tbody>{body}</tbody></table>"


def _cell_tag(value) -> str:
    numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    return f'<td class="num">{_cell(value)}</td>' if numeric else f"<td>{_cell(value)}</td>"


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return _number(float(value))
    return _text(value)


def _number(value: float) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    """Four significant digits (at least the units), trailing zeros after the point dropped."""
    magnitude = abs(value)
    if not (magnitude == 0 or 0.01 <= magnitude < 1e5):
        return f"{value:.3g}"
    text = f"{value:.{max(0, 3 - math.floor(math.log10(magnitude or 1)))}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def _text(value) -> str:
    return html.escape(str(value), quote=True)


def _data_url(jpeg_bytes: bytes) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(jpeg_bytes).decode()


def jpeg(image: np.ndarray, max_side: int, quality: int = 85) -> bytes:
    """(h, w, 3) RGB, uint8 or float in [0, 1] -> JPEG bytes, downscaled to at most `max_side` a side."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
    scale = max_side / max(image.shape[:2])
    if scale < 1.0:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
