"""Rendering a textured head with exact cameras: synthetic views and snapshots.

Two renderers give the same image for the same `K, R, t` (DESIGN.md convention:
x_cam = R X + t, pixel = K x_cam / z, pixel centres at integer coordinates):

- `raycast`: Open3D's `RaycastingScene`, the texture looked up through the hit's
  barycentrics (bilinear). Deterministic and fast; the synthetic datasets use it.
- `render_offscreen`: Open3D's `OffscreenRenderer` (Filament on Mesa's CPU Vulkan
  driver). Some frames stall for many seconds and two live renderers in one process
  abort, so it runs in a worker process with a time-out, one renderer each.

Both pass cx + 0.5, cy + 0.5 to Open3D, which puts pixel centres at half integers.
"""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from .errors import MeshError
from .lens import straighten
from .io import write_image
from .raycasting import raycasting_scene

LIGHT_DIRECTION = np.array([0.35, 0.45, 1.0])  # camera axes, the way light travels: from the upper left behind the viewer


@dataclass(frozen=True)
class RenderParams:
    """How to render: image `size` (w, h) in pixels; `lit` Lambertian shading (snapshots)
    or unlit texture colour (synthetic data); `background` RGB in [0, 1]; `timeout_s`
    for a whole offscreen job (seconds)."""
    size: tuple[int, int] = (640, 480)
    lit: bool = False
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    timeout_s: float = 120.0


@dataclass(frozen=True)
class Rendering:
    """`color` (h, w, 3) float32 RGB in [0, 1]; `depth` (h, w) float32 camera z in mesh
    units, `inf` where no surface is seen. The ray caster also gives, in camera axes,
    `normals` (h, w, 3) float32, unit, turned towards the camera (zero off the surface)
    and `rays` (h, w, 3) float32, each pixel's viewing direction with unit z."""
    color: np.ndarray
    depth: np.ndarray
    normals: np.ndarray | None = None
    rays: np.ndarray | None = None

    @property
    def mask(self) -> np.ndarray:
        """(h, w) bool: the silhouette."""
        return np.isfinite(self.depth)


class RenderTimeout(RuntimeError):
    """The offscreen renderer did not finish within its time-out."""


# ---------------------------------------------------------------- ray casting
def raycast(mesh: o3d.geometry.TriangleMesh, K: np.ndarray, R: np.ndarray, t: np.ndarray,
            params: RenderParams = RenderParams(), distortion: tuple[float, float] | None = None) -> Rendering:
    """Render `mesh` seen by the camera `K` (3, 3), `R` (3, 3), `t` (3,) by casting one ray
    through each pixel centre; with `distortion` (k1, k2) the lens bends each ray as
    `io.Cameras.project` does (radial, on normalised coordinates)."""
    arrays = mesh_arrays(mesh)
    scene = raycasting_scene(arrays["vertices"], arrays["triangles"])
    w, h = params.size
    rays = camera_rays(K, R, t, params.size, distortion)
    hit = scene.cast_rays(rays)
    directions = rays.numpy()[..., 3:]
    depth = hit["t_hit"].numpy().astype(np.float32)  # ray directions have unit camera z
    ids = hit["primitive_ids"].numpy().astype(np.int64)
    bary_uv = hit["primitive_uvs"].numpy()
    seen = np.isfinite(depth)
    color = np.empty((h, w, 3), np.float32)
    color[:] = params.background
    tri = ids[seen]
    bary = np.column_stack([1.0 - bary_uv[seen].sum(1), bary_uv[seen]])  # (n, 3) weights of v0, v1, v2
    albedo = surface_colour(arrays, tri, bary)
    world_dirs = directions[seen]
    normals = np.einsum("nk,nkd->nd", bary, arrays["vertex_normals"][arrays["triangles"][tri]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    normals *= np.sign(-np.sum(normals * world_dirs, axis=1))[:, None]  # two-sided: towards the camera
    if params.lit:
        albedo *= _lambert(normals, R)[:, None]
    color[seen] = albedo
    normal_image = np.zeros((h, w, 3), np.float32)
    normal_image[seen] = normals @ np.asarray(R).T
    return Rendering(color, depth, normal_image, (directions @ np.asarray(R).T).astype(np.float32))


def camera_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int],
                distortion: tuple[float, float] | None = None) -> o3d.core.Tensor:
    """(h, w, 6) rays for `RaycastingScene`: the camera centre and, per pixel centre, the
    world direction whose camera z is 1. A distorted pixel's ray is found by inverting
    the lens (`lens.straighten`)."""
    w, h = size
    if distortion is None or not np.any(distortion):
        return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(_open3d_intrinsics(K)), o3d.core.Tensor(extrinsic_matrix(R, t)), w, h)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xd = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], axis=-1)  # zero skew (io.Cameras)
    x = straighten(xd, distortion)
    directions = np.concatenate([x, np.ones((h, w, 1))], axis=-1) @ np.asarray(R)  # Rᵀ d, per pixel
    origins = np.broadcast_to(-np.asarray(R).T @ np.asarray(t), (h, w, 3))
    return o3d.core.Tensor(np.concatenate([origins, directions], axis=-1).astype(np.float32))


def surface_colour(arrays: dict, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Colour (n, 3) float32 at points given by triangle ids `tri` (n,) and barycentric
    weights `bary` (n, 3): the texture (bilinear), else vertex colours, else light grey."""
    if "texture" in arrays:
        uv = np.einsum("nk,nkd->nd", bary, arrays["uvs"][tri])
        return _bilinear(arrays["texture"], uv)
    if "vertex_colors" in arrays:
        return np.einsum("nk,nkd->nd", bary, arrays["vertex_colors"][arrays["triangles"][tri]]).astype(np.float32)
    return np.full((len(tri), 3), 0.8, np.float32)


def _bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample `texture` (th, tw, 3) float32 at Open3D UVs `uv` (n, 2) (origin at the image's
    top-left corner), texel centres at half-texel offsets, edges clamped."""
    th, tw = texture.shape[:2]
    x = np.clip(uv[:, 0] * tw - 0.5, 0, tw - 1)
    y = np.clip(uv[:, 1] * th - 0.5, 0, th - 1)
    x0 = np.minimum(x.astype(np.int64), tw - 2 if tw > 1 else 0)
    y0 = np.minimum(y.astype(np.int64), th - 2 if th > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, tw - 1), np.minimum(y0 + 1, th - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
    bottom = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def _lambert(normals: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Shade (n,) in [0.3, 1]: ambient plus a diffuse light from the camera's upper left;
    `normals` (n, 3) unit, world axes, turned towards the camera."""
    light = -R.T @ (LIGHT_DIRECTION / np.linalg.norm(LIGHT_DIRECTION))  # towards the light, world axes
    return 0.3 + 0.7 * np.clip(normals @ light, 0.0, 1.0)


# ---------------------------------------------------------------- offscreen renderer
def render_offscreen(mesh: o3d.geometry.TriangleMesh, K: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray]],
                     params: RenderParams = RenderParams()) -> list[Rendering]:
    """Render `mesh` from each pose `(R, t)` with Open3D's OffscreenRenderer, in one worker
    process; raise RenderTimeout when it takes longer than `params.timeout_s`."""
    job = {"arrays": mesh_arrays(mesh), "K": np.asarray(K, float), "params": params,
           "poses": [(np.asarray(R, float), np.asarray(t, float)) for R, t in poses]}
    with tempfile.TemporaryDirectory(prefix="o3dface-render-") as tmp:
        job_file, result_file = Path(tmp) / "job.pickle", Path(tmp) / "result.pickle"
        job_file.write_bytes(pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL))
        command = [sys.executable, "-c", f"from {__name__} import _worker_main; _worker_main()",
                   str(job_file), str(result_file)]
        try:
            done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  timeout=params.timeout_s)
        except subprocess.TimeoutExpired:
            raise RenderTimeout(f"the offscreen renderer took longer than {params.timeout_s:g} s") from None
        if not result_file.is_file():
            tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:]
            raise RenderTimeout(f"the offscreen renderer exited with code {done.returncode} {tail}")
        status, result = pickle.loads(result_file.read_bytes())
    if status != "ok":
        raise RuntimeError(f"offscreen rendering failed: {result}")
    return [Rendering(color, depth) for color, depth in result]


def _worker_main() -> None:
    """Worker process: read the job file, render with one renderer, write the result file;
    leave through os._exit so no renderer teardown runs (it can abort)."""
    job_file, result_file = Path(sys.argv[1]), Path(sys.argv[2])
    try:
        result = ("ok", _render_job(pickle.loads(job_file.read_bytes())))
    except Exception as e:  # reported to the parent, which raises it
        result = ("error", f"{type(e).__name__}: {e}")
    partial = result_file.with_suffix(".partial")
    partial.write_bytes(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
    os.replace(partial, result_file)
    os._exit(0)


def _render_job(job: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    rendering = o3d.visualization.rendering
    params: RenderParams = job["params"]
    w, h = params.size
    renderer = rendering.OffscreenRenderer(w, h)
    renderer.scene.view.set_post_processing(False)
    renderer.scene.view.set_antialiasing(False)
    renderer.scene.set_background(np.array([*params.background, 1.0], np.float32))
    mesh, material = _filament_mesh(job["arrays"], params.lit)
    renderer.scene.add_geometry("mesh", mesh, material)
    if params.lit:
        renderer.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS, [0.0, 0.0, -1.0])
    results = []
    K = _open3d_intrinsics(job["K"])
    for R, t in job["poses"]:
        if params.lit:
            renderer.scene.scene.set_sun_light(R.T @ LIGHT_DIRECTION, [1.0, 1.0, 1.0], 60000)
        renderer.setup_camera(K, extrinsic_matrix(R, t), w, h)
        color = np.asarray(renderer.render_to_image(), np.float32)[..., :3] / 255.0
        depth = np.asarray(renderer.render_to_depth_image(z_in_view_space=True), np.float32)
        results.append((color, depth))
    return results


def _filament_mesh(arrays: dict, lit: bool):
    """A legacy TriangleMesh and material for the renderer: float32 texture in [0, 1]
    and white vertex colours, so unlit colours are exactly the texture's."""
    rendering = o3d.visualization.rendering
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(arrays["vertices"]),
                                     o3d.utility.Vector3iVector(arrays["triangles"]))
    mesh.vertex_normals = o3d.utility.Vector3dVector(arrays["vertex_normals"])
    material = rendering.MaterialRecord()
    material.shader = "defaultLit" if lit else "defaultUnlit"
    if "texture" in arrays:
        flipped = arrays["uvs"].reshape(-1, 2) * [1.0, -1.0] + [0.0, 1.0]  # Filament's v runs upwards
        mesh.triangle_uvs = o3d.utility.Vector2dVector(flipped)
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.ones_like(arrays["vertices"]))
        material.albedo_img = o3d.geometry.Image(np.ascontiguousarray(arrays["texture"]))
    elif "vertex_colors" in arrays:
        mesh.vertex_colors = o3d.utility.Vector3dVector(arrays["vertex_colors"])
    else:
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.full_like(arrays["vertices"], 0.8))
    return mesh, material


# ---------------------------------------------------------------- snapshots
@dataclass(frozen=True)
class SnapshotParams:
    """Snapshots: image `size` (w, h); `views` name -> camera yaw in degrees about the
    head's vertical axis (positive: towards the subject's left); `margin` how much
    larger than the mesh's bounding sphere the view is; `backend` "offscreen", "raycast"
    or "auto" (offscreen, falling back to ray casting when it times out)."""
    size: tuple[int, int] = (640, 640)
    views: tuple[tuple[str, float], ...] = (("front", 0.0), ("three_quarter", 45.0), ("profile", 90.0))
    margin: float = 1.1
    backend: str = "auto"
    timeout_s: float = 120.0


def snapshots(mesh: o3d.geometry.TriangleMesh, out_dir: str | Path,
              params: SnapshotParams = SnapshotParams(), protect=()) -> list[Path]:
    """Lit front, three-quarter and profile views of a head in the head frame (Y up, +Z
    out of the face), framed automatically; one PNG per view in `out_dir`, written atomically."""
    V = np.asarray(mesh.vertices)
    lo, hi = V.min(axis=0), V.max(axis=0)
    target, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    K = intrinsics(params.size)
    half_fov = np.arctan(min(params.size) / 2 / K[0, 0])
    distance = params.margin * radius / np.sin(half_fov)
    poses = [orbit_pose(target, distance, yaw) for _, yaw in params.views]
    render_params = RenderParams(params.size, lit=True, timeout_s=params.timeout_s)
    images = _render_any(mesh, K, poses, render_params, params.backend)
    return [write_image(Path(out_dir) / f"{name}.png", image.color, protect)
            for (name, _), image in zip(params.views, images)]


def _render_any(mesh, K, poses, params: RenderParams, backend: str) -> list[Rendering]:
    if backend not in ("auto", "offscreen", "raycast"):
        raise ValueError(f"unknown backend {backend!r}")
    if backend != "raycast":
        try:
            return render_offscreen(mesh, K, poses, params)
        except RenderTimeout as e:
            if backend == "offscreen":
                raise
            print(f"o3dface: {e}; ray casting instead", file=sys.stderr)
    return [raycast(mesh, K, R, t, params) for R, t in poses]


def intrinsics(size: tuple[int, int], focal_mm: float = 50.0) -> np.ndarray:
    """K (3, 3) of a lens of `focal_mm` in 35 mm-equivalent terms (full-frame diagonal
    43.27 mm) on a `size` (w, h) image, principal point at the image centre, square pixels."""
    w, h = size
    f = focal_mm / 43.27 * np.hypot(w, h)
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def orbit_pose(target: np.ndarray, distance: float, yaw_deg: float,
               pitch_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera `distance` from `target` (3,), looking at it, moved `yaw_deg`
    about the world Y axis from the +Z side (positive towards +X) and raised `pitch_deg`."""
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    offset = distance * np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    return look_at(np.asarray(target, float) + offset, target)


# ---------------------------------------------------------------- shared pieces
def mesh_arrays(mesh: o3d.geometry.TriangleMesh) -> dict:
    """The plain arrays both renderers use: vertices (n, 3), triangles (m, 3), vertex
    normals (n, 3), and when present uvs (m, 3, 2) with texture (th, tw, 3) float32
    in [0, 1] (the first texture only), or vertex_colors (n, 3)."""
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, np.int64)
    if len(V) == 0 or len(F) == 0:
        raise MeshError(None, "cannot render a mesh without vertices and triangles")
    normals = o3d.geometry.TriangleMesh(mesh)
    normals.compute_vertex_normals()
    arrays = {"vertices": V, "triangles": F, "vertex_normals": np.asarray(normals.vertex_normals)}
    textures = [np.asarray(img) for img in mesh.textures if not np.asarray(img).size == 0]
    if textures and mesh.has_triangle_uvs():
        arrays["uvs"] = np.asarray(mesh.triangle_uvs, float).reshape(-1, 3, 2)
        arrays["texture"] = _float_rgb(textures[0])
    elif mesh.has_vertex_colors():
        arrays["vertex_colors"] = np.asarray(mesh.vertex_colors, float)
    return arrays


def _float_rgb(image: np.ndarray) -> np.ndarray:
    """A texture of any Open3D dtype / channel count -> (h, w, 3) float32 in [0, 1]."""
    image = image if image.ndim == 3 else image[..., None]
    image = np.repeat(image, 3, axis=2) if image.shape[2] == 1 else image[..., :3]
    scale = 255.0 if image.dtype == np.uint8 else (65535.0 if image.dtype == np.uint16 else 1.0)
    return np.ascontiguousarray(image, np.float32) / np.float32(scale)


def extrinsic_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 world-to-camera matrix [R | t]."""
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, t
    return E


def _open3d_intrinsics(K: np.ndarray) -> np.ndarray:
    """Open3D puts pixel i's centre at i + 0.5: a point that K projects to x must land in
    pixel round(x), whose centre Open3D calls x + 0.5, so shift the principal point by +0.5
    (measured: tests/test_render.py, silhouette against the projected hull)."""
    K = np.array(K, float)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def look_at(centre: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera at `centre` (3,) looking at `target` (3,) with world `up` pointing
    up in the image (OpenCV axes: x right, y down, z forward)."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ np.asarray(centre, float)
