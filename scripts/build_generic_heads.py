#!/usr/bin/env python3
"""Build the coarse (~170 vertices) and dense (~1,400) generic heads from the ICT Face Model.

The deformation stage (Section 3.2 of the paper) fits one of these to a subject.

Steps, for each mesh: read the ICT neutral head keeping the file's vertex order; remove
the pockets a face mask must not have (eyelid rims, nostrils, inner lips: vertices whose
outward normal ray hits the mesh again within `pocket_depth_cm`); cut the front of the
head with two planes; close the eye, nostril and mouth openings; decimate by quadric
edge collapse (pymeshlab) to the target vertex count and split long boundary edges;
move the nearest vertex onto each of the nine labelled ICT landmarks; relax the other
vertices on the source surface with Delaunay edge flips, so that triangles are well
shaped (radius-edge ratio <= 2). Writes
`{name}.ply`, `{name}.json` (labels, bands, landmark positions), the ICT licence, a
README and a picture of both meshes with their labels.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pymeshlab
from trimesh.intersections import slice_faces_plane

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "scripts")]

from o3dface import io  # noqa: E402
from o3dface.labels import BAND_BOUNDARIES, LABELS  # noqa: E402
from generic_head_geometry import (  # noqa: E402
    SourceSurface, boundary_vertices, mean_edge_length, radius_edge_ratio, raycasting_scene,
    relax, split_long_boundary_edges, vertex_normals)

ICT_OBJ = "ict_facekit/ict_face_and_headneck_only_tri.obj"
ICT_LANDMARKS = "ict_facekit/landmarks_from_README.json"
ICT_LICENCE = "ict_facekit/LICENSE_MIT.txt"

# Multi-PIE 68 indices of the nine labels. The ICT head has x to the subject's left,
# so the landmarks with x < 0 (36, 39, 48) are the subject's right.
MULTI_PIE_INDEX = {
    "right_eye_outer": 36, "right_eye_inner": 39, "left_eye_inner": 42,
    "left_eye_outer": 45, "nose_tip": 30, "mouth_right": 48, "mouth_left": 54,
    "nose_bridge": 27, "chin": 8,
}


@dataclass(frozen=True)
class HeadSpec:
    """One generic mesh: its name, vertex count and the region of the ICT head it covers
    (cm, head frame: keep z > z_min and y > y_min)."""
    name: str
    target_vertices: int
    z_min: float
    y_min: float


@dataclass(frozen=True)
class BuildParams:
    """pocket_depth_cm: a vertex whose outward normal ray meets the surface again within
    this distance is inside a pocket (nostril, inner lip, eyelid rim) and is removed.
    max_hole_edges: openings up to this many boundary edges are closed (the outer cut
    is longer). boundary_split: boundary edges longer than this many mean edge lengths
    are split. relax_rounds, relax_step: rounds of Delaunay flips + smoothing, and the
    fraction of the way to the neighbours' mean a vertex moves in each."""
    pocket_depth_cm: float = 1.0
    max_hole_edges: int = 400
    boundary_split: float = 1.3
    relax_rounds: int = 30
    relax_step: float = 0.5


SPECS = (
    HeadSpec("coarse", 170, z_min=4.5, y_min=-9.0),
    HeadSpec("dense", 1400, z_min=3.0, y_min=-9.0),
)


# ---------------------------------------------------------------- source
def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A triangle OBJ -> vertices (n, 3) float64 cm, triangles (m, 3) int64, in the
    file's vertex order (Open3D's reader would split vertices at UV seams)."""
    vertices, faces = [], []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("v "):
            vertices.append(line.split()[1:4])
        elif line.startswith("f "):
            faces.append([token.split("/")[0] for token in line.split()[1:4]])
    return np.asarray(vertices, float), np.asarray(faces, np.int64) - 1


def read_landmarks(path: Path) -> dict[str, int]:
    """The ICT vertex index of each of the nine labels."""
    multi_pie = json.loads(path.read_text(encoding="utf-8"))["multi_pie_68"]
    return {label: int(multi_pie[MULTI_PIE_INDEX[label]]) for label in LABELS}


# ---------------------------------------------------------------- the front surface
def remove_pockets(V: np.ndarray, F: np.ndarray, depth: float) -> np.ndarray:
    """Triangles of F that touch no pocket vertex: one whose outward normal ray (cm)
    meets the surface again within `depth` (inside a nostril, the lips, an eyelid rim)."""
    normals = vertex_normals(V, F)
    rays = np.hstack([V + 1e-3 * normals, normals]).astype(np.float32)
    hit = raycasting_scene(V, F).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return F[~np.any((hit < depth)[F], axis=1)]


def front_of_head(V: np.ndarray, F: np.ndarray, spec: HeadSpec, params: BuildParams) -> pymeshlab.MeshSet:
    """Cut the ICT head with the planes z = z_min and y = y_min, keep the largest piece,
    and close its openings (eyes, nostrils, mouth), oriented with normals outwards."""
    V, F = slice_faces_plane(V, F, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, spec.z_min]))[:2]
    V, F = slice_faces_plane(V, F, np.array([0.0, 1.0, 0.0]), np.array([0.0, spec.y_min, 0.0]))[:2]
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(V, F))
    meshes.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(1e-6))
    meshes.meshing_remove_connected_component_by_face_number(mincomponentsize=len(F) // 4)
    meshes.meshing_close_holes(maxholesize=params.max_hole_edges, refinehole=True,
                               refineholeedgelen=pymeshlab.PureValue(0.3))
    meshes.meshing_re_orient_faces_coherently()
    return meshes


def decimate_to_count(front: pymeshlab.MeshSet, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge collapse (pymeshlab) of the front surface to about `target` vertices;
    the face goal is corrected from the vertex count each trial reaches."""
    goal = 2 * target
    for _ in range(6):
        trial = pymeshlab.MeshSet()
        trial.add_mesh(front.current_mesh())
        trial.meshing_decimation_quadric_edge_collapse(
            targetfacenum=goal, qualitythr=0.6, preservenormal=True, preservetopology=True,
            optimalplacement=True)
        count = trial.current_mesh().vertex_number()
        if abs(count - target) <= 1:
            break
        goal -= 2 * (count - target)
    mesh = trial.current_mesh()
    return mesh.vertex_matrix().copy(), mesh.face_matrix().astype(np.int64)


# ---------------------------------------------------------------- labels and quality
def snap_labels(V: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move, for each of the k label positions (k, 3) cm, the nearest still-free vertex
    onto it. Returns the new vertices and the k vertex indices."""
    V = V.copy()
    taken = np.zeros(len(V), bool)
    indices = np.empty(len(positions), np.int64)
    order = np.argsort(np.min(np.linalg.norm(V[None] - positions[:, None], axis=2), axis=1))
    for k in order:
        distance = np.where(taken, np.inf, np.linalg.norm(V - positions[k], axis=1))
        indices[k] = int(np.argmin(distance))
        taken[indices[k]] = True
    V[indices] = positions
    return V, indices


# ---------------------------------------------------------------- one mesh
@dataclass(frozen=True)
class GenericMesh:
    """A built generic mesh: vertices (n, 3) cm, triangles (m, 3), label -> vertex index."""
    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    labels: dict[str, int]


def build(V: np.ndarray, F: np.ndarray, landmarks: dict[str, int], spec: HeadSpec,
          params: BuildParams) -> GenericMesh:
    """The generic mesh of `spec` from the ICT head (V, F) and its label vertices."""
    front = front_of_head(V, remove_pockets(V, F, params.pocket_depth_cm), spec, params)
    source = front.current_mesh()
    surface = SourceSurface(source.vertex_matrix(), source.face_matrix())
    target = spec.target_vertices
    for _ in range(2):
        vertices, triangles = decimate_to_count(front, target)
        vertices, triangles = split_long_boundary_edges(
            vertices, triangles, params.boundary_split * mean_edge_length(vertices, triangles), surface)
        target -= len(vertices) - spec.target_vertices
    positions = V[[landmarks[label] for label in LABELS]]
    vertices, indices = snap_labels(vertices, positions)
    vertices, triangles = relax(vertices, triangles, indices, surface, params.relax_rounds,
                                params.relax_step)
    triangles = outward(vertices, triangles)
    return GenericMesh(spec.name, vertices, triangles, dict(zip(LABELS, indices.tolist())))


def outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """F with its (coherent) orientation turned so that normals point out of the face:
    the area-weighted mean normal has +z."""
    normal_sum = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]).sum(axis=0)
    return F if normal_sum[2] > 0 else F[:, ::-1].copy()


def measure(mesh: GenericMesh) -> dict:
    """Counts and triangle quality (radius-edge ratio) of a built mesh."""
    ratio = radius_edge_ratio(mesh.vertices, mesh.triangles)
    return {"vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
            "boundary_vertices": int(boundary_vertices(mesh.triangles).size),
            "radius_edge_max": round(float(ratio.max()), 3),
            "radius_edge_above_sqrt2": round(float(np.mean(ratio > np.sqrt(2))), 4)}


# ---------------------------------------------------------------- picture
def render_panel(mesh: GenericMesh, yaw_deg: float, size: tuple[int, int] = (460, 520),
                 names: bool = True) -> np.ndarray:
    """(h, w, 3) uint8 RGB: the mesh ray-cast from `yaw_deg` about the vertical axis,
    shaded by the normals, triangle edges dark, visible labelled vertices marked (and
    named when `names`)."""
    width, height = size
    yaw = np.radians(yaw_deg)
    turn = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    R = np.diag([1.0, -1.0, -1.0]) @ turn  # camera on +z looking at the face, y down
    centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    extent = float(np.ptp(mesh.vertices @ R.T, axis=0)[:2].max())
    distance = 8 * extent
    t = -R @ centre + np.array([0.0, 0.0, distance])
    focal = 0.85 * min(width, height) * distance / extent
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, t
    scene = raycasting_scene(mesh.vertices, mesh.triangles)
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), width, height)
    hits = scene.cast_rays(rays)
    depth = hits["t_hit"].numpy()
    hit = np.isfinite(depth)
    direction = rays.numpy()[..., 3:]
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    shade = np.abs(np.sum(hits["primitive_normals"].numpy() * direction, axis=-1))
    image = np.full((height, width, 3), 255, np.uint8)
    image[hit] = (np.array([214, 200, 186]) * (0.3 + 0.7 * shade[hit, None])).astype(np.uint8)
    ids = np.where(hit, hits["primitive_ids"].numpy().astype(np.int64), -1)
    edge = np.zeros_like(hit)
    edge[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    edge[1:, :] |= ids[1:, :] != ids[:-1, :]
    image[edge & hit] = (image[edge & hit] * 0.45).astype(np.uint8)
    _mark_labels(image, mesh, K, R, t, depth, names)
    return image


def _mark_labels(image, mesh: GenericMesh, K, R, t, depth, names: bool) -> None:
    """Draw each labelled vertex that the depth map shows as visible, with its name."""
    for label, index in mesh.labels.items():
        camera = R @ mesh.vertices[index] + t
        x, y = (K @ camera)[:2] / camera[2]
        col, row = int(np.floor(x)), int(np.floor(y))
        inside = 0 <= row < depth.shape[0] and 0 <= col < depth.shape[1]
        # t_hit of pinhole rays is z-depth; a label in a crease may sit up to a few mm
        # behind the chord triangles bridging it, which still counts as visible.
        if not inside or depth[row, col] < camera[2] - 0.25:
            continue
        centre = (int(round(x)), int(round(y)))
        cv2.circle(image, centre, 5, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(image, centre, 4, (220, 30, 30), -1, cv2.LINE_AA)
        if names:
            below = label in ("right_eye_inner", "left_eye_inner", "mouth_right", "mouth_left")
            corner = (centre[0] - 4 * len(label) // 2, centre[1] + (16 if below else -9))
            cv2.putText(image, label.replace("_", " "), corner, cv2.FONT_HERSHEY_SIMPLEX, 0.32,
                        (120, 0, 0), 1, cv2.LINE_AA)


def picture(meshes: list[GenericMesh]) -> np.ndarray:
    """Front and three-quarter views of each mesh, side by side, titled."""
    panels = []
    for mesh in meshes:
        for yaw in (0.0, -35.0):
            panel = render_panel(mesh, yaw, names=yaw == 0.0)
            title = f"{mesh.name}: {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles"
            cv2.putText(panel, title, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
            panels.append(panel)
    return np.hstack(panels)


# ---------------------------------------------------------------- output
def write_outputs(meshes: list[GenericMesh], landmarks_cm: dict[str, list[float]], data: Path,
                  out: Path, params: BuildParams) -> dict[str, dict]:
    """Write {name}.ply / {name}.json per mesh, the ICT licence, README and picture."""
    report = {}
    for mesh in meshes:
        triangle_mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                                  o3d.utility.Vector3iVector(mesh.triangles))
        triangle_mesh.compute_vertex_normals()
        io.write_mesh(out / f"{mesh.name}.ply", triangle_mesh)
        report[mesh.name] = measure(mesh)
        io.write_json(out / f"{mesh.name}.json", {
            "labels": mesh.labels,
            "bands": {band: list(labels) for band, labels in BAND_BOUNDARIES.items()},
            "landmarks_cm": landmarks_cm,
            "source": f"ICT Face Model light neutral head ({ICT_OBJ}), "
                      f"built by scripts/build_generic_heads.py",
            "units": "cm",
            "quality": report[mesh.name],
        })
    shutil.copyfile(data / ICT_LICENCE, out / "LICENSE_ICT_MIT.txt")
    io.write_text(out / "README.md", readme(report, params))
    io.write_image(out / "generic_heads.png", picture(meshes))
    return report


def readme(report: dict[str, dict], params: BuildParams) -> str:
    """The README of the generic meshes: what they are, their numbers, source and licence."""
    regions = "; ".join(f"{spec.name}: z > {spec.z_min} cm, y > {spec.y_min} cm" for spec in SPECS)
    rows = "\n".join(
        f"| {name} | {r['vertices']} | {r['triangles']} | {r['boundary_vertices']} | "
        f"{r['radius_edge_max']:.2f} | {100 * r['radius_edge_above_sqrt2']:.1f} % |"
        for name, r in report.items())
    return f"""# Generic head meshes

`coarse.ply` and `dense.ply` are the generic heads that the deformation stage fits to a
subject (Section 3.2 of the paper). `{{name}}.json` maps each of the nine labels to its
vertex index (`labels`), names the band boundaries (`bands`), and records each label's
position (`landmarks_cm`), which is also the labelled vertex's position. Units cm, head
frame: Y up, +Z out of the face, X to the subject's left.

![generic heads](generic_heads.png)

| mesh | vertices | triangles | boundary vertices | max radius-edge ratio | above sqrt(2) |
|---|---|---|---|---|---|
{rows}

## The inside of the mouth
`mouth_interior.ply` (cm, the same frame) is the ICT head's inner lips and the front of
its mouth cavity, the surfaces behind the lips that the generic heads close over:
`filters.mouth.add_mouth_interior` appends it to a deformed head, placed by the
similarity from the nine labels of `mouth_interior.json` (`landmarks_cm`, the dense
head's) onto the head's. `scripts/build_mouth_interior.py` made it from
`assets/ict/generic_neutral_face_headneck.obj`: the triangles in the mouth's box that a
ray from the front does not meet first, remeshed isotropically (pymeshlab, 0.15 cm
edges), those of radius-edge ratio above 1.9 dropped and the largest piece kept; its
figures are in `mouth_interior.json`. Same source and licence as below.

## Source and licence
Derived from the ICT Face Model (ICT-FaceKit) light generic neutral head, MIT licence,
"Copyright (c) 2020 USC Institute for Creative Technologies" (`LICENSE_ICT_MIT.txt`).
`scripts/build_generic_heads.py` made them: it removed the pockets of the surface
(nostrils, inner lips, eyelid rims: vertices whose normal ray meets the surface within
{params.pocket_depth_cm} cm), cut the face and front of the head with two planes ({regions}), closed the eye,
nostril and mouth openings, decimated by quadric edge collapse (pymeshlab), split long
boundary edges, moved the nearest vertex onto each labelled ICT landmark (Multi-PIE 68
points 36, 39, 42, 45, 30, 48, 54, 27, 8), and relaxed the other vertices on the source
surface with Delaunay edge flips.
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                        help="folder holding ict_facekit/ (default: ../shared/data from the repository)")
    parser.add_argument("--out", type=Path, default=REPO / "assets" / "generic",
                        help="output folder (default: assets/generic)")
    args = parser.parse_args(argv)
    obj = args.data / ICT_OBJ
    if not obj.is_file():
        parser.error(f"{obj}: ICT head not found (give --data)")
    params = BuildParams()
    V, F = read_obj(obj)
    landmarks = read_landmarks(args.data / ICT_LANDMARKS)
    landmarks_cm = {label: V[index].tolist() for label, index in landmarks.items()}
    meshes = [build(V, F, landmarks, spec, params) for spec in SPECS]
    report = write_outputs(meshes, landmarks_cm, args.data, args.out, params)
    for name, numbers in report.items():
        print(f"{args.out / name}.ply: {numbers}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
