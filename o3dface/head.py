"""The generic head model (Section 3.2 of the paper): a mesh, the vertex of each of the
nine labels, and the four horizontal bands of the local scaling (Section 3.3).

Two meshes ship in `assets/generic/` (built from the ICT Face Model by
`scripts/build_generic_heads.py`): "coarse" (~170 vertices) and "dense" (~1,400), in cm
in the head frame (Y up, +Z out of the face, X to the subject's left). A user mesh can
be used instead, with a labels JSON of the same schema.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from .errors import InputError, SchemaError
from .io import read_mesh, validate_surface
from .labels import BAND_BOUNDARIES, LABELS

ASSETS = Path(__file__).resolve().parents[1] / "assets"
GENERIC_NAMES: tuple[str, ...] = ("coarse", "dense")


@dataclass(frozen=True)
class GenericHead:
    """A generic head: `mesh` (units of its file), `labels[label] = vertex index`, and
    `bands[boundary] = labels` whose mean height cuts the mesh (eyes, nose, mouth)."""
    mesh: o3d.geometry.TriangleMesh
    labels: dict[str, int]
    bands: dict[str, tuple[str, ...]]

    @property
    def vertices(self) -> np.ndarray:
        """(n, 3) float64 vertex positions (a copy)."""
        return np.asarray(self.mesh.vertices).copy()

    def landmark_positions(self) -> dict[str, np.ndarray]:
        """label -> (3,) float64 position of its vertex."""
        vertices = np.asarray(self.mesh.vertices)
        return {label: vertices[index].copy() for label, index in self.labels.items()}

    def band_levels(self) -> np.ndarray:
        """(3,) float64 heights y of the band boundaries, top to bottom: the mean y of
        each boundary's labels (eye corners, nose tip, mouth corners)."""
        vertices = np.asarray(self.mesh.vertices)
        return np.array([vertices[[self.labels[label] for label in labels], 1].mean()
                         for labels in self.bands.values()])

    def band_index(self) -> np.ndarray:
        """(n,) int64 band of each vertex, 0..3 top to bottom: 0 above the eye level,
        1 between eyes and nose tip, 2 between nose tip and mouth, 3 below the mouth."""
        y = np.asarray(self.mesh.vertices)[:, 1]
        return np.sum(y[:, None] < self.band_levels()[None, :], axis=1).astype(np.int64)


def load_generic(name: str | Path = "dense", labels: str | Path | None = None) -> GenericHead:
    """A generic head: `name` is "coarse" or "dense" (the bundled meshes), or the path
    of a mesh file whose labels JSON is `labels` (default: the mesh path with .json)."""
    if isinstance(name, str) and name in GENERIC_NAMES:
        mesh_path = ASSETS / "generic" / f"{name}.ply"
    elif isinstance(name, Path) or Path(name).suffix or len(Path(name).parts) > 1:
        mesh_path = Path(name)
    else:
        raise InputError("generic head", f"unknown name {name!r}: use one of "
                         f"{', '.join(GENERIC_NAMES)} or the path of a mesh file")
    labels_path = Path(labels) if labels is not None else mesh_path.with_suffix(".json")
    mesh = read_mesh(mesh_path)
    validate_surface(mesh, mesh_path)
    vertex_labels, bands = read_head_labels(labels_path, len(mesh.vertices))
    return GenericHead(mesh, vertex_labels, bands)


def read_head_labels(path: str | Path, vertex_count: int) -> tuple[dict[str, int], dict[str, tuple[str, ...]]]:
    """A labels JSON ({"labels": {label: vertex index}, "bands": {...}}) -> labels, bands;
    every label of LABELS present, indices in [0, vertex_count); bands default to
    BAND_BOUNDARIES."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError(path, "labels file not found (the generic head needs one beside its mesh)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SchemaError(path, f"not valid JSON ({error})") from None
    raw = doc.get("labels") if isinstance(doc, dict) else None
    if not isinstance(raw, dict):
        raise SchemaError(path, 'no "labels" object mapping each label to a vertex index')
    missing = [label for label in LABELS if label not in raw]
    if missing:
        raise SchemaError(path, f"labels missing: {', '.join(missing)}")
    labels = {}
    for label, index in raw.items():
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < vertex_count:
            raise SchemaError(path, f"label {label!r}: vertex index {index!r} is not an integer "
                                    f"in [0, {vertex_count})")
        labels[label] = index
    return labels, _read_bands(path, doc.get("bands"), labels)


def _read_bands(path: Path, raw, labels: dict[str, int]) -> dict[str, tuple[str, ...]]:
    """The band boundaries of a labels JSON: three named, non-empty lists of labels."""
    if raw is None:
        return dict(BAND_BOUNDARIES)
    if not isinstance(raw, dict) or set(raw) != set(BAND_BOUNDARIES):
        raise SchemaError(path, f'"bands" must name exactly {", ".join(BAND_BOUNDARIES)}')
    bands = {}
    for band in BAND_BOUNDARIES:
        members = raw[band]
        if not isinstance(members, list) or not members or any(m not in labels for m in members):
            raise SchemaError(path, f'band {band!r}: needs a non-empty list of known labels, got {members!r}')
        bands[band] = tuple(members)
    return bands
