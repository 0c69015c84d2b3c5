"""The inside of the mouth behind a deformed head's closed lips.

The generic heads close the mouth: a photograph shows the lips' outside, and S1 and S2
reach no further. A head has more: the inner lips and the cavity behind them, a
centimetre deep where the lips part. `add_mouth_interior` appends the ICT head's own
(`assets/generic/mouth_interior.ply`, built by `scripts/build_mouth_interior.py`) as a
separate sheet, placed by the similarity that maps its nine labels onto the deformed
head's, so that the model has the surface a scan of the mouth has (measured: the face
RMS of ict:118, whose lips part, 0.0116 -> 0.0057 camera-aligned; the sample's real
scan, which has no inside, 0.0032 -> 0.0031). The sheet is hidden behind the lips and
takes its colours from the texture there.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import open3d as o3d

from ..head import ASSETS
from ..io import read_mesh
from ..labels import LABELS
from ..transforms import fit_similarity
from .quality import make_mesh

MOUTH_INTERIOR = ASSETS / "generic" / "mouth_interior.ply"
MIN_LABELS = 4


@dataclass(frozen=True)
class MouthInterior:
    """The sheet: vertices (n, 3) and triangles (m, 3) in the generic head's frame (cm),
    and the nine labels' positions (label -> (3,)) in that frame."""
    vertices: np.ndarray
    triangles: np.ndarray
    landmarks: dict[str, np.ndarray]


@dataclass(frozen=True)
class MouthReport:
    """vertices, triangles: what was appended; label_rms: the RMS distance between the
    placed labels and the head's (the similarity's misfit), in the head's units, over
    the `labels` placed by."""
    vertices: int
    triangles: int
    label_rms: float
    labels: int


def load_mouth_interior(path=MOUTH_INTERIOR) -> MouthInterior:
    """The bundled mouth interior and its labels (`<path>.json`)."""
    mesh = read_mesh(path)
    doc = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    landmarks = {label: np.asarray(doc["landmarks_cm"][label], float) for label in LABELS}
    return MouthInterior(np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy(), landmarks)


def add_mouth_interior(mesh: o3d.geometry.TriangleMesh, landmarks: Mapping[str, np.ndarray],
                       interior: MouthInterior) -> tuple[o3d.geometry.TriangleMesh, MouthReport | None]:
    """A copy of `mesh` with `interior` appended (its vertices after the mesh's, so the
    mesh's vertex indices hold), placed by the similarity from its labels onto
    `landmarks` (label -> (3,): the labels' positions on `mesh`; both mouth corners and
    at least `MIN_LABELS` in all). Without them, `mesh` itself and None: the mouth
    cannot be placed."""
    shared = [label for label in LABELS if label in landmarks]  # the interior holds all nine
    if len(shared) < MIN_LABELS or not {"mouth_left", "mouth_right"} <= set(shared):
        return mesh, None
    source = np.array([interior.landmarks[label] for label in shared])
    target = np.array([np.asarray(landmarks[label], float) for label in shared])
    placement = fit_similarity(source, target)
    label_rms = float(np.sqrt(np.mean(np.sum((placement.apply(source) - target) ** 2, axis=1))))
    vertices = np.asarray(mesh.vertices)
    out = make_mesh(np.vstack([vertices, placement.apply(interior.vertices)]),
                    np.vstack([np.asarray(mesh.triangles), interior.triangles + len(vertices)]))
    return out, MouthReport(len(interior.vertices), len(interior.triangles), label_rms, len(shared))
