#!/usr/bin/env python3
"""Build the inside of the generic mouth from the ICT Face Model: the surfaces behind the
lips that no photograph of a closed or barely parted mouth shows (the inner lips and the
front of the mouth's cavity), which the generic heads leave out (they close the mouth).

Steps: read the ICT neutral head (`assets/ict`); keep its triangles within the mouth's
box (across the mouth corners, about the mouth line, from 2.5 cm behind the corners)
whose corners a ray from straight in front does not meet first (the outer lips stay the
generic heads'); remesh them isotropically (pymeshlab) and drop the triangles of
radius-edge ratio above `MAX_RATIO` and all but the largest piece, so that the sheet
keeps a reconstruction's mesh quality. Writes `assets/generic/mouth_interior.ply` (cm,
head frame) and `mouth_interior.json` (the nine labels' positions it is placed by, from
`dense.json`, and its figures).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pymeshlab

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "scripts")]

from o3dface import io  # noqa: E402
from build_generic_heads import read_obj  # noqa: E402
from generic_head_geometry import radius_edge_ratio, raycasting_scene  # noqa: E402

HALF_WIDTH_CM, HALF_HEIGHT_CM, DEPTH_CM = 2.7, 1.0, 2.5
EDGE_CM = 0.15
MAX_RATIO = 1.9


def hidden_mouth(V: np.ndarray, F: np.ndarray, mouth: np.ndarray) -> np.ndarray:
    """The triangles of F in the mouth's box whose corners are not the first surface a
    ray from the front (along -z) meets."""
    box = ((np.abs(V[:, 0] - mouth[0]) < HALF_WIDTH_CM) & (np.abs(V[:, 1] - mouth[1]) < HALF_HEIGHT_CM)
           & (V[:, 2] > mouth[2] - DEPTH_CM))
    front = V[:, 2].max() + 10.0
    rays = np.hstack([V[:, :2], np.full((len(V), 1), front), np.tile([0.0, 0.0, -1.0], (len(V), 1))])
    first = raycasting_scene(V, F).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    hidden = box & (np.abs(front - first - V[:, 2]) > 0.05)
    return F[hidden[F].all(axis=1)]


def remeshed(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sheet (V, F) remeshed to EDGE_CM edges, its poorly shaped triangles dropped,
    its largest connected piece kept, unused vertices removed."""
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(V, F))
    meshes.meshing_remove_unreferenced_vertices()
    meshes.meshing_isotropic_explicit_remeshing(iterations=12, targetlen=pymeshlab.PureValue(EDGE_CM),
                                                featuredeg=60, checksurfdist=True,
                                                maxsurfdist=pymeshlab.PureValue(0.02))
    V, F = meshes.current_mesh().vertex_matrix(), meshes.current_mesh().face_matrix()
    F = F[radius_edge_ratio(V, F) <= MAX_RATIO]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    pieces, sizes, _ = mesh.cluster_connected_triangles()
    mesh.remove_triangles_by_mask(np.asarray(pieces) != int(np.argmax(sizes)))
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "assets" / "generic")
    args = parser.parse_args(argv)
    V, F = read_obj(REPO / "assets" / "ict" / "generic_neutral_face_headneck.obj")
    landmarks = json.loads((args.out / "dense.json").read_text(encoding="utf-8"))["landmarks_cm"]
    mouth = (np.array(landmarks["mouth_left"]) + np.array(landmarks["mouth_right"])) / 2
    vertices, triangles = remeshed(V, hidden_mouth(V, F, mouth))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    io.write_mesh(args.out / "mouth_interior.ply", mesh)
    ratio = radius_edge_ratio(vertices, triangles)
    io.write_json(args.out / "mouth_interior.json", {
        "source": "ICT Face Model light generic neutral head (MIT), scripts/build_mouth_interior.py",
        "units": "cm", "landmarks_cm": landmarks, "vertices": len(vertices), "triangles": len(triangles),
        "max_radius_edge": float(ratio.max()), "extent_cm": [vertices.min(0).tolist(), vertices.max(0).tolist()]})
    print(f"mouth interior: {len(vertices)} vertices, {len(triangles)} triangles, max radius-edge {ratio.max():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
