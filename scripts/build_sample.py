"""Build the bundled sample subject, assets/sample/lee_perry_smith/, from the Lee Perry-Smith scan.

Reads DATA/lee_perry_smith/ (LeePerrySmith.glb, Map-COL.jpg, the licence); writes
head.obj + head.mtl + head_texture.jpg (the scan with its albedo bound through its UVs),
scan.ply (UV seams merged, cut to what a range scanner sees: the ground truth), landmarks.json (the nine
labels on the surface), landmarks.png (views with the landmarks drawn, to check them),
README.md and the licence. The scan keeps its units; one translation along x puts its
facial mid-plane, fitted by registering the mirrored face onto it, at x = 0.

The landmarks come from front_clicks.json (committed beside the outputs): a front
camera and the labels' pixels in the view it sees (--write-front writes that view).
Each click is cast onto the surface; the midline labels are then refined on the surface
around their hits (README.md says how).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy.ndimage import gaussian_filter1d

from o3dface.capture.synth import range_scan_surface
from o3dface.errors import InputError, MeshError, SchemaError
from o3dface.io import (Landmarks, atomic_path, read_image, write_image, write_landmarks,
                        write_mesh, write_text)
from o3dface.labels import LABELS, MIDLINE, MIRROR_PAIRS
from o3dface.raycasting import first_hits, mesh_scene

REPO = Path(__file__).resolve().parents[1]

ATTRIBUTION = ("Infinite, 3D Head Scan by Lee Perry-Smith (Infinite-Realities, ir-ltd.net), "
               "based on a work at triplegangers.com, licensed CC BY 3.0")
LICENCE = "LeePerrySmith_License.txt"
FRONT_Z = 100.0  # z of the origins of front rays, far in front of the face (scan units)
MIRROR = np.array([-1.0, 1.0, 1.0])  # reflection through the mid-plane x = 0


@dataclass(frozen=True)
class Scan:
    """The scan as stored: `vertices` (n, 3) float64 scan units, `faces` (m, 3) int,
    `uvs` (n, 2) per-vertex texture coordinates (OBJ convention: v up), `texture` a file,
    `weld` (n,) int: each vertex's index among the distinct positions (UV seams merged)."""
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    texture: Path
    weld: np.ndarray


@dataclass(frozen=True)
class Camera:
    """A pinhole camera, DESIGN.md convention: pixel = K (R X + t) / z, `size` (w, h)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) scan points -> (n, 2) pixels."""
        pix = (points @ self.R.T + self.t) @ self.K.T
        return pix[:, :2] / pix[:, 2:3]

    def directions(self, pixels: np.ndarray) -> np.ndarray:
        """(n, 2) pixels -> (n, 3) unit ray directions in the scan frame."""
        d = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(self.K).T @ self.R
        return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class MidlineParams:
    """Search of the midline labels on the surface around their clicks.

    `half_size`: half-side of the square searched around a click (scan units: the nose
    tip, the bridge's saddle and the chin's underside lie well inside it, the glabella and
    the throat outside); `step`: its sampling (scan units); `smoothing`: Gaussian sigma
    of the chin profile before its slope is taken (scan units; triangles are ~0.05)."""
    half_size: float = 0.15
    step: float = 0.002
    smoothing: float = 0.01


# ---------------------------------------------------------------- main
def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        return build(args)
    except InputError as e:
        print(f"build_sample: {e}", file=sys.stderr)
        return 2


def build(args) -> int:
    """Every output, from the scan and the clicks named by `args`."""
    source = args.data / "lee_perry_smith"
    protect = (source, args.clicks)
    scan = read_scan(source)
    offset = midplane_offset(scan)
    scan = replace(scan, vertices=scan.vertices - [offset, 0.0, 0.0])
    surface = merged_surface(scan)
    camera, clicks = read_front_view(args.clicks)
    if args.write_front:
        write_image(args.write_front, render(scan, surface, camera, shade=False), protect)
    points = place_landmarks(surface, camera, clicks, MidlineParams())
    height = float(np.asarray(surface.vertices)[:, 1].max() - points["chin"][1])
    out = args.out
    write_textured_obj(out / "head.obj", scan, protect)
    ground_truth = range_scan_surface(surface)
    write_mesh(out / "scan.ply", ground_truth, protect)
    write_landmarks(out / "landmarks.json", Landmarks(points, "scan", height), protect)
    write_image(out / "landmarks.png", landmark_sheet(scan, surface, points, height), protect)
    with atomic_path(out / LICENCE, protect) as tmp:
        shutil.copyfile(source / LICENCE, tmp)
    write_text(out / "README.md", readme_text(scan, offset, points, height), protect)
    print(f"wrote {out}/: head.obj + head.mtl + head_texture.jpg ({len(scan.vertices)} vertices), "
          f"scan.ply ({len(ground_truth.vertices)} vertices), landmarks.json (head height "
          f"{height:.3f}), landmarks.png, README.md, {LICENCE}; x shifted by {-offset:+.4f}")
    return 0


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    out = REPO / "assets" / "sample" / "lee_perry_smith"
    p.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                   help="folder holding lee_perry_smith/ (default: ../shared/data beside the repo)")
    p.add_argument("--out", type=Path, default=out, help="output folder (default: %(default)s)")
    p.add_argument("--clicks", type=Path, default=out / "front_clicks.json",
                   help="front camera and label clicks (default: %(default)s)")
    p.add_argument("--write-front", type=Path, metavar="PNG",
                   help="also write the front view the clicks are made in")
    return p.parse_args(argv)


# ---------------------------------------------------------------- scan
def read_scan(folder: Path) -> Scan:
    """LeePerrySmith.glb + Map-COL.jpg -> Scan, in the file's vertex order."""
    glb, texture = folder / "LeePerrySmith.glb", folder / "Map-COL.jpg"
    for path in (glb, texture, folder / LICENCE):
        if not path.is_file():
            raise InputError(path, "file not found (is --data the folder holding lee_perry_smith/?)")
    mesh = trimesh.load(glb, force="mesh", process=False)
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise MeshError(glb, "expected one texture coordinate per vertex")
    read_image(texture)
    # Map-COL.jpg is laid out for the file's raw glTF v read with OBJ's v-up convention;
    # trimesh returns 1 - v (glTF's v-down turned v-up), so undo that flip.
    uvs = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
    vertices = np.asarray(mesh.vertices, float)
    _, weld = np.unique(np.round(vertices, 6), axis=0, return_inverse=True)
    return Scan(vertices, np.asarray(mesh.faces), uvs, texture, weld.ravel())


def midplane_offset(scan: Scan) -> float:
    """x of the facial mid-plane (scan units): the face (z > 0.3, y > -0.8, |x| < 1.6, the
    front of the head above the neck) mirrored through x = 0 and registered onto the scan
    by ICP; the registration's x translation is twice the plane's offset (its rotation,
    under 0.3 degrees on this scan, is left out)."""
    V = scan.vertices
    face = V[(V[:, 2] > 0.3) & (V[:, 1] > -0.8) & (np.abs(V[:, 0]) < 1.6)]
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(V))
    mirror = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(face * MIRROR))
    reg = o3d.pipelines.registration.registration_icp(
        mirror, target, 0.3, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=200))
    return float(reg.transformation[0, 3] / 2.0)


def merged_surface(scan: Scan) -> o3d.geometry.TriangleMesh:
    """The scan with its vertices at equal positions merged -> closed manifold TriangleMesh
    with vertex normals."""
    vertices = np.zeros((scan.weld.max() + 1, 3))
    vertices[scan.weld] = scan.vertices
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(scan.weld[scan.faces]))
    if not (mesh.is_edge_manifold(allow_boundary_edges=False) and mesh.is_vertex_manifold()
            and mesh.is_orientable()):
        raise MeshError("LeePerrySmith.glb", "not a closed manifold once UV seams are merged")
    mesh.compute_vertex_normals()
    return mesh


def write_textured_obj(path: Path, scan: Scan, protect) -> None:
    """OBJ (one vt per vertex, same indices) + MTL + the albedo JPEG copied byte for byte."""
    texture_name, mtl_name = f"{path.stem}_texture.jpg", f"{path.stem}.mtl"
    with atomic_path(path.parent / texture_name, protect) as tmp:
        shutil.copyfile(scan.texture, tmp)
    write_text(path.parent / mtl_name, "newmtl skin\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\n"
                                       f"illum 1\nmap_Kd {texture_name}\n", protect)
    with atomic_path(path, protect) as tmp, tmp.open("w", encoding="utf-8") as fh:
        fh.write(f"# {ATTRIBUTION}\nmtllib {mtl_name}\nusemtl skin\n")
        np.savetxt(fh, scan.vertices, fmt="v %.6f %.6f %.6f")
        np.savetxt(fh, scan.uvs, fmt="vt %.6f %.6f")
        np.savetxt(fh, np.repeat(scan.faces + 1, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")


# ---------------------------------------------------------------- landmarks
def read_front_view(path: Path) -> tuple[Camera, dict[str, np.ndarray]]:
    """front_clicks.json -> (Camera, {label: (2,) pixel}); all nine labels must be clicked."""
    if not path.is_file():
        raise SchemaError(path, "file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        camera = Camera(np.array(doc["K"], float), np.array(doc["R"], float),
                        np.array(doc["t"], float), tuple(doc["image_size"]))
        clicks = {k: np.array(doc["clicks"][k], float) for k in LABELS}
    except json.JSONDecodeError as e:
        raise SchemaError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except (KeyError, TypeError, ValueError) as e:
        raise SchemaError(path, f"missing or malformed entry: {e}") from None
    return camera, clicks


def place_landmarks(surface, camera: Camera, clicks, params: MidlineParams) -> dict[str, np.ndarray]:
    """The nine labels in 3D on `surface` ((3,) float64 each, scan units): each click
    cast onto the surface, the midline labels then refined around their hits."""
    scene = mesh_scene(surface)
    pixels = np.array([clicks[k] for k in LABELS])
    t = first_hits(scene, np.tile(camera.centre, (len(LABELS), 1)), camera.directions(pixels))
    if not np.all(np.isfinite(t)):
        raise InputError("front_clicks.json", "a click misses the scan")
    points = dict(zip(LABELS, camera.centre + t[:, None] * camera.directions(pixels)))
    for label in MIDLINE:
        points[label] = refine_midline(scene, label, points[label], params)
    return points


def refine_midline(scene, label: str, hit: np.ndarray, params: MidlineParams) -> np.ndarray:
    """The midline label `label` near its clicked surface point `hit` (3,), from the height
    field z(x, y) seen from the front over a square around it:
    nose_tip: the point furthest forward (max z: pronasale, Multi-PIE 30);
    nose_bridge: the saddle of the nose ridge, the deepest of its highest points
    (min over y of max over x of z: sellion, Multi-PIE 27);
    chin: on the mid-plane profile x = 0 near the click's height, where the tangent is
    nearest to horizontal (max dz/dy): the chin's lower edge seen from the front (Multi-PIE 8)."""
    centre = np.array([0.0, hit[1]]) if label == "chin" else hit[:2]
    xs, ys, z = height_field(scene, centre, params)
    if label == "nose_tip":
        iy, ix = np.unravel_index(np.argmax(z), z.shape)
    elif label == "nose_bridge":
        iy = int(np.argmin(z.max(axis=1)))
        ix = int(np.argmax(z[iy]))
    else:
        ix = len(xs) // 2
        profile = gaussian_filter1d(z[:, ix], params.smoothing / params.step)
        iy = int(np.argmax(np.gradient(profile, ys)))
    return np.array([xs[ix], ys[iy], z[iy, ix]])


def height_field(scene, centre: np.ndarray, params: MidlineParams):
    """Front rays (towards -z) over a square of half-side `params.half_size` around
    `centre` (x, y) -> xs (n,), ys (n,), z (n, n) of the first surface hits (scan units)."""
    offsets = np.arange(-params.half_size, params.half_size + params.step / 2, params.step)
    xs, ys = centre[0] + offsets, centre[1] + offsets
    gx, gy = np.meshgrid(xs, ys)
    origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, FRONT_Z)])
    t = first_hits(scene, origins, np.tile([0.0, 0.0, -1.0], (gx.size, 1)))
    if not np.all(np.isfinite(t)):
        raise InputError("front_clicks.json", f"the search square around {centre} leaves the scan")
    return xs, ys, FRONT_Z - t.reshape(gx.shape)


# ---------------------------------------------------------------- pictures
def render(scan: Scan, surface, camera: Camera, shade: bool) -> np.ndarray:
    """Ray-cast the textured scan -> (h, w, 3) float RGB in [0, 1] on white; `shade`
    multiplies a head-light Lambert term on the smooth normals of `surface` (the welded
    scan: same triangles in the same order)."""
    scene = mesh_scene(surface)
    w, h = camera.size
    ii, jj = np.meshgrid(np.arange(w), np.arange(h))
    directions = camera.directions(np.column_stack([ii.ravel(), jj.ravel()]).astype(float))
    rays = np.hstack([np.tile(camera.centre, (len(directions), 1)), directions])
    ans = scene.cast_rays(o3d.core.Tensor(rays, dtype=o3d.core.float32))
    hit = np.isfinite(ans["t_hit"].numpy())
    corners = scan.faces[ans["primitive_ids"].numpy()[hit]]
    b = ans["primitive_uvs"].numpy()[hit].astype(float)
    weights = np.column_stack([1.0 - b.sum(axis=1), b])[:, :, None]
    uv = (weights * scan.uvs[corners]).sum(axis=1)
    texture = read_image(scan.texture).astype(np.float32) / 255.0
    th, tw = texture.shape[:2]
    colour = texture[np.clip(((1.0 - uv[:, 1]) * th).astype(int), 0, th - 1),
                     np.clip((uv[:, 0] * tw).astype(int), 0, tw - 1)]
    if shade:
        normals = (weights * np.asarray(surface.vertex_normals)[scan.weld[corners]]).sum(axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        lambert = np.abs(np.sum(normals * directions[hit.ravel()], axis=1))
        colour = colour * (0.45 + 0.55 * lambert)[:, None]
    image = np.ones((h * w, 3), np.float32)
    image[hit.ravel()] = colour
    return image.reshape(h, w, 3)


def landmark_sheet(scan: Scan, surface, points: dict[str, np.ndarray], height: float) -> np.ndarray:
    """Top: front and three-quarter views (camera 35 degrees towards the subject's left).
    Bottom: front zooms of the right eye, the left eye and the mouth, and the profile
    from the subject's right. Landmarks drawn as crosses with names, hidden ones as grey dots."""
    front, three_quarter = np.array([0.0, 0.0, 1.0]), np.array([np.sin(0.61), 0.0, np.cos(0.61)])
    middle = np.mean([points[k] for k in LABELS], axis=0)
    profile_centre = (points["nose_bridge"] + points["chin"]) / 2
    views = [(middle, front, 0.85 * height, (800, 900)), (middle, three_quarter, 0.85 * height, (800, 900)),
             ((points["right_eye_outer"] + points["right_eye_inner"]) / 2, front, 0.18 * height, (400, 400)),
             ((points["left_eye_outer"] + points["left_eye_inner"]) / 2, front, 0.18 * height, (400, 400)),
             ((points["mouth_right"] + points["mouth_left"]) / 2, front, 0.24 * height, (400, 400)),
             (profile_centre, np.array([-1.0, 0.0, 0.0]), 0.7 * height, (400, 400))]
    scene = mesh_scene(surface)
    panels = []
    for target, direction, span, size in views:
        camera = look_at(target, direction, span, size)
        image = np.ascontiguousarray((render(scan, surface, camera, shade=True) * 255).astype(np.uint8))
        draw_landmarks(image, camera, points, visible(scene, camera, points))
        panels.append(image)
    return np.vstack([np.hstack(panels[:2]), np.hstack(panels[2:])])


def look_at(target: np.ndarray, direction: np.ndarray, span: float, size) -> Camera:
    """A camera 40 units from `target` along the unit `direction`, looking at it, Y up;
    `span` (scan units) at the target fills the image height."""
    distance = 40.0
    z = -direction / np.linalg.norm(direction)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.array([x, np.cross(z, x), z])
    f = size[1] / span * distance
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1]])
    return Camera(K, R, -R @ (target + distance * direction), size)


def visible(scene, camera: Camera, points: dict[str, np.ndarray], lift: float = 0.02) -> dict[str, bool]:
    """Whether each landmark can be seen from the camera: its ray reaches it (to 0.1 %
    of `lift`) before any surface, or reaches it lifted by `lift` (scan units) along the
    surface normal (so that points on a silhouette, seen by grazing rays, count as seen)."""
    P = np.array([points[k] for k in LABELS])
    closest = scene.compute_closest_points(o3d.core.Tensor(P, dtype=o3d.core.float32))
    seen = np.zeros(len(P), bool)
    for target, slack in ((P, 1e-3 * lift), (P + lift * closest["primitive_normals"].numpy(), 0.0)):
        offsets = target - camera.centre
        distance = np.linalg.norm(offsets, axis=1)
        t = first_hits(scene, np.tile(camera.centre, (len(P), 1)), offsets / distance[:, None])
        seen |= t > distance - slack
    return dict(zip(LABELS, seen))


def draw_landmarks(image, camera: Camera, points, shown: dict[str, bool]) -> None:
    """Draw the landmarks on `image` (in place): a green cross and the name for each
    visible one (names away from the mid-plane, flipped where they would leave the
    image), a grey dot for each hidden one."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.42
    pixels = camera.project(np.array([points[k] for k in LABELS]))
    for label, (u, v) in zip(LABELS, pixels):
        p = (int(round(u)), int(round(v)))
        if not shown[label]:
            cv2.circle(image, p, 2, (150, 150, 150), -1, cv2.LINE_AA)
            continue
        cv2.drawMarker(image, p, (0, 230, 0), cv2.MARKER_CROSS, 12, 1, cv2.LINE_AA)
        width = cv2.getTextSize(label, font, scale, 1)[0][0]
        left = p[0] - 8 - width if points[label][0] < -0.05 else p[0] + 8
        if left < 0 or left + width >= image.shape[1]:
            left = p[0] + 8 if left < 0 else p[0] - 8 - width
        origin = (left, p[1] + (-8 if "eye_outer" in label or label == "nose_bridge" else 18))
        cv2.putText(image, label, origin, font, scale, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.putText(image, label, origin, font, scale, (20, 20, 160), 1, cv2.LINE_AA)


# ---------------------------------------------------------------- README
def readme_text(scan: Scan, offset: float, points: dict[str, np.ndarray], height: float) -> str:
    pairs = "".join(f"\n  - {r} / {l}: {100 * np.linalg.norm(points[r] - points[l] * MIRROR) / height:.1f} %"
                    for r, l in MIRROR_PAIRS)
    return f"""# Sample subject: Lee Perry-Smith head scan

{ATTRIBUTION}. Licence: `{LICENCE}` (CC BY 3.0 Unported).

Built by `scripts/build_sample.py` from `LeePerrySmith.glb` and `Map-COL.jpg`:
- `head.obj`, `head.mtl`, `head_texture.jpg`: the scan ({len(scan.vertices)} vertices,
  {len(scan.faces)} triangles) with `Map-COL.jpg` bound through its UVs (the glTF file
  names no texture); read it with `o3dface.io.read_mesh`.
- `scan.ply`: the ground truth: the same surface with the vertices duplicated along UV
  seams merged, no UVs, outward oriented, cut to what a cylindrical range scanner sees
  (facets reached by some ray from outside within 10 degrees of horizontal, as the
  paper's Cyberware scans): the eye sockets behind the closed lids and the inside of the
  mouth and nostrils are left out, since no photograph can see them.
- `landmarks.json`: the nine labels on the surface, with `head_height` = top of the
  scan minus the chin's y ({height:.4f}).
- `landmarks.png`: front and three-quarter views, zooms of the eyes and the mouth, and
  the profile, with the landmarks drawn (grey dots: hidden in that view).
- `front_clicks.json`: a front camera (K, R, t, DESIGN.md convention) and the labels'
  pixels in the view it sees, from which the script places the landmarks.

Frame: the scan's units, Y up, face towards +Z, X to the subject's left. The one change
to the geometry is a translation of {-offset:+.4f} along x, applied to both meshes, that
puts the face's mid-plane (fitted by registering the mirrored face onto the scan) at x = 0.

Landmarks: each click is cast onto the surface. Eye corners are the ends of the closed
lid fissures, mouth corners the ends of the lip line, clicked on 3x renders of the
shaded geometry and of the texture. They are not symmetrised: this face is not
symmetric at that scale (the eyes and the nose bridge sit about 0.025 to the subject's
right of the nose tip, the left fissure is shorter, the mouth tilts), and averaging
mirrored pairs would move corners off their features. Distance from each right
landmark to its mirrored partner, in head heights:{pairs}

The midline labels are refined on the surface near their clicks: `nose_tip` is the
point furthest forward, `nose_bridge` the saddle of the nose ridge (its deepest point
between the eyes), `chin` the point of the profile under the chin where its tangent is
nearest to horizontal (its lower edge seen from the front).
"""


if __name__ == "__main__":
    sys.exit(main())
