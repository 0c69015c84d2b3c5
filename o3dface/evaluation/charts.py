"""Pictures of numbers and images, with no 3D: histograms, sheets of tiles (a batch's
contact sheet), tables as heat maps, the colour map and its bar. OpenCV draws them;
nothing here needs Open3D, so a batch's client writes its summary without loading it.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io import write_image


def histogram(values: np.ndarray, path: Path, label: str, bins: int = 40, size=(720, 400), protect=()) -> Path:
    """A histogram of `values` (n,) with its axis labelled `label`, written as PNG."""
    w, h = size
    margin = 50
    counts, edges = np.histogram(values, bins=bins, range=(0.0, float(np.percentile(values, 99.5)) or 1.0))
    image = np.full((h, w, 3), 255, np.uint8)
    plot_w, plot_h = w - 2 * margin, h - 2 * margin
    bar_w = plot_w / bins
    tops = (counts / max(counts.max(), 1) * plot_h).astype(int)
    for i, top in enumerate(tops):
        x0 = int(margin + i * bar_w)
        cv2.rectangle(image, (x0, h - margin - top), (int(x0 + bar_w) - 1, h - margin), (70, 110, 200), -1)
    cv2.line(image, (margin, h - margin), (w - margin, h - margin), (0, 0, 0), 1)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        x = int(margin + frac * plot_w)
        cv2.putText(image, f"{edges[0] + frac * (edges[-1] - edges[0]):.4f}", (x - 25, h - margin + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    stats = f"{label}: n={len(values)}  RMS={np.sqrt(np.mean(values ** 2)):.4f}  median={np.median(values):.4f}"
    cv2.putText(image, stats, (margin, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return write_image(path, image, protect)


def tile_sheet(tiles: list[np.ndarray], labels: list[str], path: Path, tile: int = 192, protect=(),
               max_side: int = 8192, columns: int | None = None) -> Path:
    """Images (each (h, w, 3), uint8 or float in [0, 1]) scaled to `tile` pixels square,
    each labelled, in rows of `columns` (default: a near-square grid) on white (tiles
    shrink so that no side passes `max_side`: 10,000 heads still make one readable-size
    sheet); written as PNG."""
    columns = columns or int(np.ceil(np.sqrt(len(tiles))))
    rows = int(np.ceil(len(tiles) / columns))
    tile = max(16, min(tile, max_side // columns))
    sheet = np.ones((rows * tile, columns * tile, 3))
    for i, (image, text) in enumerate(zip(tiles, labels)):
        image = np.asarray(image, float) / (255.0 if np.asarray(image).dtype == np.uint8 else 1.0)
        small = cv2.resize(image, (tile, tile), interpolation=cv2.INTER_AREA)
        r, c = divmod(i, columns)
        sheet[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = captioned(small, text, tile / 480)
    return write_image(path, sheet, protect)


def table_heat_map(values: np.ndarray, row_names: list[str], column_names: list[str], vmax: float,
                   path: Path, title: str = "", cell=(44, 22), protect=()) -> Path:
    """A (rows, columns) table of figures as coloured cells (turbo, 0 .. vmax, clipped),
    each with its value x 1000 (white on dark cells); NaN cells (a run that failed or is missing) grey with
    "x"; row names on the left, column names above, a colour bar below; written as PNG."""
    values = np.asarray(values, float)
    if values.shape != (len(row_names), len(column_names)):
        raise ValueError(f"values {values.shape} do not match {len(row_names)} rows x {len(column_names)} columns")
    cw, ch = cell
    left, top = 12 + 8 * max(len(n) for n in row_names), 40 if title else 24
    width = max(left + cw * len(column_names) + 8, 320)
    grid = np.ones((top + ch * len(row_names) + 4, width, 3))
    colours = colour_map(np.nan_to_num(values, nan=0.0).ravel() / vmax).reshape(*values.shape, 3)
    colours[np.isnan(values)] = 0.75
    cells = np.repeat(np.repeat(colours, ch, axis=0), cw, axis=1)
    grid[top:top + cells.shape[0], left:left + cells.shape[1]] = cells
    image = (grid * 255).astype(np.uint8)
    text = lambda s, x, y, size=0.4, ink=(0, 0, 0): cv2.putText(image, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, size,
                                                                ink, 1, cv2.LINE_AA)
    dark = colours @ np.array([0.3, 0.59, 0.11]) < 0.45
    if title:
        text(title, 6, 16, 0.45)
    for j, name in enumerate(column_names):
        text(name, left + j * cw + 3, top - 6, 0.35)
    for i, name in enumerate(row_names):
        text(name, 4, top + i * ch + ch - 7)
        for j, value in enumerate(values[i]):
            text("x" if np.isnan(value) else f"{1000 * value:.1f}", left + j * cw + 5, top + i * ch + ch - 7, 0.35,
                 (255, 255, 255) if dark[i, j] else (0, 0, 0))
    return write_image(path, np.vstack([image / 255.0, colour_bar(width, vmax)]), protect)


def colour_map(x: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1] (clipped) -> (n, 3) RGB in [0, 1], OpenCV's turbo map."""
    levels = np.clip(np.rint(np.clip(x, 0.0, 1.0) * 255), 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(levels[:, None], cv2.COLORMAP_TURBO)[:, 0]
    return bgr[:, ::-1] / 255.0


def colour_bar(width: int, vmax: float, height: int = 48) -> np.ndarray:
    ramp = colour_map(np.linspace(0.0, 1.0, width - 80))
    bar = np.ones((height, width, 3))
    bar[8:24, 40:width - 40] = ramp[None]
    image = (bar * 255).astype(np.uint8)
    for frac in (0.0, 0.5, 1.0):
        x = int(40 + frac * (width - 80))
        text = f"{frac * vmax:.3f}" + ("+" if frac == 1.0 else "")
        cv2.putText(image, text, (x - 20, 42), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return image / 255.0


def captioned(image: np.ndarray, text: str, scale: float = 1.0) -> np.ndarray:
    """`text` in black at the top left of a float image, sized for a 480-pixel tile times `scale`."""
    out = (np.clip(image, 0, 1) * 255).astype(np.uint8)
    cv2.putText(out, text, (max(2, round(12 * scale)), max(10, round(30 * scale))), cv2.FONT_HERSHEY_SIMPLEX,
                0.9 * max(scale, 0.35), (0, 0, 0), max(1, round(2 * scale)), cv2.LINE_AA)
    return out / 255.0
