"""Build assets/ict/ from the ICT-FaceKit data: what `o3dface synth --subject ict:SEED`
needs at run time to make a new person.

Writes:
  generic_neutral_face_headneck.obj (+ .mtl)  the generic head, copied byte for byte
                                 (11,248 vertices in the file's order, its UVs)
  identity_modes.npz             deltas (modes, 11248, 3) float16, cm: the leading
                                 identity modes; caps: the eye and mouth openings as
                                 oriented boundary loops, with the UV squares their
                                 caps are painted in
  expressions.npz                deltas (57, 11248, 3) float16, cm, and names: the
                                 expression blendshapes (ARKit-style names), weights in [0, 1]
  labels.json                    the nine labels -> vertex indices (Multi-PIE 68 points)
  skin_masks.png                 RGBA masks in the UV atlas (u/2, 1 - v): lips, brows,
                                 beard area, cheek/nose redness
  LICENSE_MIT.txt, README.md     licence and attribution
  three_identities.png           three seeds, front and three-quarter, lit

Run: .venv/bin/python scripts/build_ict_assets.py [--data ../shared/data] [--out assets/ict]
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from o3dface.capture.synth import SynthParams, framing, ict_subject, read_obj_in_order
from o3dface.io import write_image
from o3dface.render import RenderParams, orbit_pose, raycast

REPO = Path(__file__).resolve().parents[1]
OBJ_NAME = "ict_face_and_headneck_only_tri.obj"
MASK_SIZE = (1024, 512)  # (w, h) of the whole atlas, u in [0, 2]
# Multi-PIE 68 indices of the labels; "right" is the subject's right (x < 0 on this mesh).
MULTI_PIE = {"right_eye_outer": 36, "right_eye_inner": 39, "left_eye_inner": 42, "left_eye_outer": 45,
             "nose_tip": 30, "mouth_right": 48, "mouth_left": 54, "nose_bridge": 27, "chin": 8}
CAP_SQUARE = 0.05  # side of a cap's UV square, in atlas v units (= u units / 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO / ".." / "shared" / "data",
                        help="the shared data folder holding ict_facekit/ (default: ../shared/data)")
    parser.add_argument("--out", type=Path, default=REPO / "assets" / "ict", help="output folder")
    parser.add_argument("--modes", type=int, default=40, help="leading identity modes to keep")
    args = parser.parse_args()
    src = args.data / "ict_facekit"
    args.out.mkdir(parents=True, exist_ok=True)
    for name in (OBJ_NAME, "ICTFaceModelMaterial.mtl", "LICENSE_MIT.txt"):
        shutil.copyfile(src / name, args.out / (name if name != OBJ_NAME else "generic_neutral_face_headneck.obj"))
    V, VT, Fv, Ft = read_obj_in_order(src / OBJ_NAME)
    multi_pie = json.loads((src / "landmarks_from_README.json").read_text())["multi_pie_68"]
    labels = {label: int(multi_pie[i]) for label, i in MULTI_PIE.items()}
    (args.out / "labels.json").write_text(json.dumps({"vertex_indices": labels, "multi_pie_68": MULTI_PIE}, indent=1) + "\n")
    deltas = np.load(src / "ict_identity_morph_deltas_100.npz")["deltas"][:args.modes, :len(V)]
    loops = oriented_boundary_loops(Fv, V)
    coverage = uv_coverage(VT, Ft)
    squares = free_squares(coverage, 3)
    np.savez_compressed(args.out / "identity_modes.npz", deltas=deltas.astype(np.float16),
                        cap_right_eye=loops["right_eye"], cap_left_eye=loops["left_eye"],
                        cap_mouth=loops["mouth"], cap_squares=np.array(squares))
    expressions = np.load(src / "ict_expression_deltas.npz")
    np.savez_compressed(args.out / "expressions.npz", deltas=expressions["deltas"][:, :len(V)].astype(np.float16),
                        names=expressions["names"])
    masks = skin_masks(V, VT, Fv, Ft, np.array(multi_pie))
    cv2.imwrite(str(args.out / "skin_masks.png"), cv2.cvtColor(masks, cv2.COLOR_RGBA2BGRA))
    (args.out / "README.md").write_text(README)
    rms = np.sqrt((np.linalg.norm(deltas, axis=2) ** 2).mean(axis=1))
    figure = three_identities(args.out / "three_identities.png", (1, 2, 3))
    print(f"wrote {figure}")
    print(f"wrote {args.out}: {len(V)} vertices, {args.modes} modes "
          f"(rms displacement of a unit coefficient: mode 0 {rms[0]:.3f} cm, mode {args.modes - 1} {rms[-1]:.3f} cm)")


def oriented_boundary_loops(F: np.ndarray, V: np.ndarray) -> dict[str, np.ndarray]:
    """The eye and mouth openings: each an index loop in the faces' edge direction, so a
    cap fan (loop[i+1], loop[i], centre) is oriented like its neighbours."""
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]
    successor = dict(boundary.tolist())
    n = len(V)
    graph = coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    loops = {}
    for comp in np.unique(component[boundary[:, 0]]):
        start = int(boundary[component[boundary[:, 0]] == comp][0, 0])
        loop = [start]
        while successor[loop[-1]] != start:
            loop.append(successor[loop[-1]])
        centre = V[loop].mean(axis=0)
        if centre[2] < 5:  # the neck opening stays open
            continue
        name = "mouth" if abs(centre[0]) < 1 else ("right_eye" if centre[0] < 0 else "left_eye")
        loops[name] = np.array(loop, np.int32)
    return loops


def uv_coverage(VT: np.ndarray, Ft: np.ndarray) -> np.ndarray:
    """(h, w) bool of MASK_SIZE: the atlas texels some triangle covers."""
    w, h = MASK_SIZE
    atlas = atlas_pixels(VT)[Ft]  # (m, 3, 2)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, list(np.rint(atlas * 8).astype(np.int32)), 1, shift=3)
    return cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0


def atlas_pixels(VT: np.ndarray) -> np.ndarray:
    """OBJ texture coordinates (u in [0, 2], v up) -> atlas pixel coordinates (k, 2)."""
    w, h = MASK_SIZE
    return np.column_stack([VT[:, 0] / 2 * w - 0.5, (1 - VT[:, 1]) * h - 0.5])


def free_squares(coverage: np.ndarray, count: int) -> list[list[float]]:
    """`count` UV squares [u0, v0, side] (Open3D UVs: u in [0, 1], v from the top) that no
    triangle touches, for the cap textures."""
    h, w = coverage.shape
    side = int(CAP_SQUARE * h)
    free = cv2.erode((~coverage).astype(np.uint8), np.ones((side + 4, side + 4), np.uint8), borderValue=0)
    rows, cols = np.nonzero(free)
    squares = []
    for _ in range(count):
        i = np.lexsort((cols, rows))[0]  # the top-most free centre, then left-most
        r, c = rows[i], cols[i]
        squares.append([(c - side / 2) / w, (r - side / 2) / h, side / h])
        keep = (np.abs(rows - r) > side + 4) | (np.abs(cols - c) > side + 4)
        rows, cols = rows[keep], cols[keep]
    return squares


def skin_masks(V, VT, Fv, Ft, multi_pie) -> np.ndarray:
    """(h, w, 4) uint8 RGBA masks in the atlas: R lips, G eyebrows, B beard area,
    A redness (cheeks, nose, ears), each smooth in [0, 255]."""
    P, front = texel_positions(V, VT, Fv, Ft)
    L = V[multi_pie]
    lips = _front_polygon(P, front, L[48:60], blur_cm=0.12)
    brows = np.maximum(_front_polyline(P, front, L[17:22], 0.55), _front_polyline(P, front, L[22:27], 0.55))
    jaw_top = L[33, 1] - 0.3
    beard = (np.clip((jaw_top - P[..., 1]) / 1.0, 0, 1) * np.clip((P[..., 1] - (L[8, 1] - 4.0)) / 2.0, 0, 1)
             * np.clip((P[..., 2] - 2.0) / 2.0, 0, 1))
    beard = np.clip(beard - 1.5 * lips, 0, 1)
    blobs = [(L[30], 1.3), (L[2] * [0.75, 1, 1] + [0, 0.8, 0.6], 2.2), (L[14] * [0.75, 1, 1] + [0, 0.8, 0.6], 2.2)]
    red = sum(np.exp(-np.sum((P - c) ** 2, axis=-1) / (2 * s * s)) for c, s in blobs)
    ears = np.exp(-((np.abs(P[..., 0]) - 7.5).clip(0) ** 2) / 2.0) * (np.abs(P[..., 0]) > 6.5)
    red = np.clip(red + 0.5 * ears, 0, 1)
    masks = np.stack([lips, brows, beard, red], axis=-1)
    return np.rint(np.clip(masks, 0, 1) * 255).astype(np.uint8)


def texel_positions(V, VT, Fv, Ft) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) position on the generic head (cm) of each atlas texel, by casting rays at
    the flat UV layout; and (h, w) bool: texels on the front of the face (+Z side)."""
    w, h = MASK_SIZE
    atlas = atlas_pixels(VT)[Ft].reshape(-1, 2)
    flat = np.column_stack([atlas, np.zeros(len(atlas))]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(flat), o3d.core.Tensor(np.arange(len(flat), dtype=np.uint32).reshape(-1, 3)))
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    rays = np.stack([gx, gy, np.ones_like(gx), np.zeros_like(gx), np.zeros_like(gx), -np.ones_like(gx)], -1)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    ids = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy()
    inside = ids != np.iinfo(np.uint32).max
    ids = np.where(inside, ids, 0)
    corners = V[Fv[ids]]  # (h, w, 3, 3)
    bary = np.stack([1 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], -1)
    P = np.einsum("hwk,hwkd->hwd", bary, corners)
    P[~inside] = [0.0, 0.0, -100.0]
    return P, inside & (P[..., 2] > 4.0)


def _front_grid(P, front, draw, blur_cm: float) -> np.ndarray:
    """Draw a shape in a frontal (x, y) grid of 0.05 cm cells, blur it, and read it at
    the front texels' (x, y): masks that follow the face's features without UV seams."""
    cell, lo = 0.05, np.array([-12.0, -12.0])
    grid = np.zeros((480, 480), np.float32)
    draw(grid, lambda pts: np.rint((pts[:, :2] - lo) / cell * [1, -1] + [0, 479]).astype(np.int32))
    grid = cv2.GaussianBlur(grid, (0, 0), blur_cm / cell)
    col = np.clip((P[..., 0] - lo[0]) / cell, 0, 479).astype(int)
    row = np.clip(479 - (P[..., 1] - lo[1]) / cell, 0, 479).astype(int)
    return np.where(front, grid[row, col], 0.0)


def _front_polygon(P, front, outline, blur_cm):
    return _front_grid(P, front, lambda g, to: cv2.fillPoly(g, [to(outline)], 1.0), blur_cm)


def _front_polyline(P, front, points, thickness_cm):
    thick = max(1, int(thickness_cm / 0.05))
    return _front_grid(P, front, lambda g, to: cv2.polylines(g, [to(points)], False, 1.0, thick), 0.15)


def three_identities(path: Path, seeds, size=(400, 480)) -> Path:
    """Front and three-quarter lit renders of `seeds` side by side (the synth cameras' framing)."""
    columns = []
    for seed in seeds:
        subject = ict_subject(seed)
        K, target, distance = framing(subject.landmarks, subject.scan, SynthParams(size=size))
        poses = [orbit_pose(target, distance, yaw) for yaw in (0.0, 35.0)]
        columns.append(np.vstack([raycast(subject.mesh, K, R, t, RenderParams(size, lit=True)).color
                                  for R, t in poses]))
    return write_image(path, np.hstack(columns))


README = """# ICT identity model (run-time copy)

Used by `o3dface synth --subject ict:SEED` to make new ground-truth heads: a head is the
generic mesh plus a weighted sum of identity modes, with a procedural skin.

- `generic_neutral_face_headneck.obj`, `ICTFaceModelMaterial.mtl`: the ICT Face Model
  "light" generic neutral head, face and head-and-neck only (11,248 vertices in the
  original order, 22,288 triangles, UVs with u in [0, 2]). Units cm, Y up, +Z forward.
- `identity_modes.npz`: `deltas`, the leading 40 of the 100 identity PCA morph targets,
  rows 0..11247 (the vertices of the OBJ), float16, cm; the eye and mouth openings as
  boundary loops (`cap_*`) and the UV squares (`cap_squares`) their caps are painted in.
- `expressions.npz`: `deltas` (57, 11248, 3) float16, cm, and `names`: the ICT model's
  expression blendshapes (ARKit-style: `jawOpen`, `eyeBlink_L`, `mouthSmile_R`, ...),
  weights in [0, 1]; `o3dface synth --expressions` changes a face from view to view with them.
- `labels.json`: the vertex of each of the nine o3dface labels (Multi-PIE 68-point
  indices 36, 39, 42, 45 eye corners, 30 nose tip, 48, 54 mouth corners, 27 nose
  bridge, 8 chin, from the ICT-FaceKit README).
- `skin_masks.png`: lips, brows, beard area and redness masks in the UV atlas, drawn by
  `scripts/build_ict_assets.py` from the landmarks (no ICT albedo exists).

Attribution: ICT-FaceKit, Copyright (c) 2020 USC Institute for Creative Technologies,
MIT License (`LICENSE_MIT.txt`); https://github.com/ICT-VGL/ICT-FaceKit. The shape modes
are built from light-stage face scans. Rebuild with `scripts/build_ict_assets.py`.
"""


if __name__ == "__main__":
    main()
