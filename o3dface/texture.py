"""A view-independent cylindrical texture map from calibrated photographs
(Section 4 of the paper, after Pighin et al. 1998).

Each texel (angle around the head's vertical axis, height) is the outermost surface point
on the ray from the axis (a ray cast inwards from outside the head: surfaces behind the
visible one, the inside of the mouth, take the colour in front of them). Its colour
blends the views that see it, weighted by how squarely each sees it (cosine between
normal and viewing direction) and how far it lies from that view's silhouette; both
weights fall smoothly to zero, so there is no seam where one view takes over from
another. The silhouette is the head's as the photo shows
it as well as the mesh's: the photo's background (the colour of its border, and what
joins the border in that colour) is cut away, so that where the mesh reaches past the
photographed head (the top of the head, the ears, a model slightly too large) no texel
takes the background. Texels no view sees are filled from the nearest seen skin (a
push-pull fill from the texels whose colour is the skin's, so that eyes, brows and lips
do not smear across the unseen parts), so that filtering never pulls in black.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from .errors import InputError
from .io import Cameras
from .parallel import in_groups, in_parallel
from .raycasting import float_tensor, mesh_scene
from .transforms import Similarity


@dataclass(frozen=True)
class TextureParams:
    """size: texture width and height in texels. cosine_power: sharpness of the
    squareness weight (cos^p). feather_px: distance from a view's silhouette, in image
    pixels, over which its weight ramps from 0 to 1. depth_tolerance: how far (relative
    to the distance from the camera) the first hit may lie from the texel's point and
    still count as seeing it. min_cosine: views seeing a texel more obliquely give it
    nothing. min_weight: texels whose summed weight is below it fade into the colour of
    their better-seen neighbours. background_tolerance: RGB levels (0-255, largest channel
    difference) within which a photo's pixel matches its border's median colour; such
    pixels joined to the border are background. skin_sigmas: the fill takes the
    well-seen texels whose colour lies within this many robust standard deviations of
    the median in every channel (skin), not eyes, brows or lips."""
    size: int = 1024
    cosine_power: float = 2.0
    feather_px: float = 12.0
    depth_tolerance: float = 2e-3
    min_cosine: float = 0.1
    min_weight: float = 0.25
    background_tolerance: float = 24.0
    skin_sigmas: float = 2.5

    def check(self) -> None:
        if not (self.size >= 8 and self.feather_px > 0 and 0 <= self.min_cosine < 1 and self.min_weight > 0
                and self.background_tolerance >= 0 and self.skin_sigmas > 0):
            raise InputError("TextureParams", "size >= 8, min_cosine in [0, 1), positive feather_px, "
                                              "min_weight and skin_sigmas, non-negative background_tolerance")


@dataclass(frozen=True)
class TextureReport:
    texels_covered: int
    texels_filled: int
    views_used: int
    seconds: float


def cylindrical_texture(mesh: o3d.geometry.TriangleMesh, cameras: Cameras, images: dict[str, np.ndarray],
                        head_frame: Similarity, params: TextureParams = TextureParams()
                        ) -> tuple[o3d.geometry.TriangleMesh, TextureReport]:
    """A copy of `mesh` with cylindrical UVs and a texture blended from `images`.

    head_frame: maps head-frame coordinates (Y up the turning axis, +Z out of the face)
    into the mesh's frame; the map's seam lies at the back of the head.
    images: view name -> (h, w, 3) uint8 RGB, calibrated by `cameras`.
    """
    params.check()
    start = time.perf_counter()
    views = [v for v in cameras.views if v in images]
    if not views:
        raise InputError(None, "no image has a calibrated camera to texture from")
    vertices = np.asarray(mesh.vertices)
    local = head_frame.inverse().apply(vertices)
    y_range = (local[:, 1].min(), local[:, 1].max())
    scene = mesh_scene(mesh)
    reach = 2.0 * head_frame.scale * float(np.hypot(local[:, 0], local[:, 2]).max())
    texels, points, normals = _texel_points(scene, head_frame, y_range, reach, params.size)
    total = np.zeros((params.size * params.size, 3))
    weight = np.zeros(params.size * params.size)
    contribution = lambda name: _view_contribution(scene, cameras, name, images[name], points, normals, params)
    for group in in_groups(views):  # a few views at once, added in their order (the same sums every run)
        for seen, w, colour in in_parallel(contribution, group):
            total[texels[seen]] += w[:, None] * colour
            weight[texels[seen]] += w
    weight = weight.reshape(params.size, params.size)
    covered = weight > 1e-6
    texture = (total.reshape(params.size, params.size, 3) / np.maximum(weight, 1e-12)[..., None]).astype(np.float32)
    del total  # float32 from here on: the fill's pyramid and blends are the stage's largest arrays
    confidence = np.clip(weight / params.min_weight, 0.0, 1.0).astype(np.float32)
    texture = _fill_uncovered(texture, confidence, _skin(texture, confidence, params.skin_sigmas))
    out = o3d.geometry.TriangleMesh(mesh)
    out.triangle_uvs = o3d.utility.Vector2dVector(_triangle_uvs(local, np.asarray(mesh.triangles), y_range))
    upright = np.clip(np.rint(texture), 0, 255).astype(np.uint8)
    out.textures = [o3d.geometry.Image(np.ascontiguousarray(upright[::-1]))]  # Open3D: bottom row first
    out.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    out.vertex_colors = o3d.utility.Vector3dVector(_vertex_colours(out, texture))
    report = TextureReport(int(covered.sum()), int((~covered).sum()), len(views), time.perf_counter() - start)
    return out, report


def _texel_points(scene, head_frame: Similarity, y_range, reach: float, size: int):
    """Cast a ray for every texel from `reach` (mesh units, beyond the mesh) out from the
    axis back towards it: the flat indices (k,) of the texels whose ray hits the mesh
    before the axis, and the (k, 3) float32 points and normals hit, in the
    mesh frame (float32 as the ray casts take them: each view's arrays over them are the
    stage's largest). A ray's origin depends on its row alone and its direction on its
    column, so the rays are assembled in float32 by broadcasting (24 MB at 1024², where the
    float64 intermediates of a meshgrid took about 170)."""
    theta = 2 * np.pi * (np.arange(size) + 0.5) / size - np.pi                       # 0 at the face (+Z), seam at the back
    height = y_range[1] - (np.arange(size) + 0.5) / size * (y_range[1] - y_range[0])  # row 0 at the top of the head
    origin = head_frame.apply(np.outer(height, [0.0, 1.0, 0.0]))                       # (size, 3) per row
    direction = np.outer(np.sin(theta), head_frame.R[:, 0]) + np.outer(np.cos(theta), head_frame.R[:, 2])  # per column
    rays = np.empty((size, size, 6), np.float32)
    rays[..., :3] = origin[:, None, :] + reach * direction[None, :, :]
    rays[..., 3:] = -direction[None, :, :]
    ans = scene.cast_rays(float_tensor(rays.reshape(-1, 6)))
    t_hit = ans["t_hit"].numpy()
    texels = np.flatnonzero(t_hit <= reach)  # a hit past the axis is the surface's far side
    row, column = np.divmod(texels, size)
    points = (origin[row] + (reach - t_hit[texels, None].astype(float)) * direction[column]).astype(np.float32)
    return texels, points, ans["primitive_normals"].numpy()[texels]


def _view_contribution(scene, cameras: Cameras, name: str, image: np.ndarray, points, normals, params):
    """What view `name` gives the texels at `points` (n, 3) with `normals` (n, 3): the
    indices of those it sees, their weights and (., 3) colours."""
    view = cameras.views[name]
    centre = view.centre.astype(np.float32)  # float32 as the points: half the memory traffic
    to_camera = centre - points
    distance = np.sqrt(np.einsum("ij,ij->i", to_camera, to_camera))
    cosine = np.einsum("ij,ij->i", normals, to_camera) / np.maximum(distance, 1e-12)
    facing = np.flatnonzero(cosine > params.min_cosine)
    pixels = cameras.project(name, points[facing])
    h, w = image.shape[:2]
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= w - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= h - 1)
    candidate, pixels = facing[inside], pixels[inside]
    rays = np.empty((len(candidate), 6), np.float32)
    rays[:, :3], rays[:, 3:] = centre, -to_camera[candidate] / distance[candidate, None]
    first = scene.cast_rays(float_tensor(rays))["t_hit"].numpy()
    visible = np.abs(first - distance[candidate]) <= params.depth_tolerance * distance[candidate]
    seen, pixels = candidate[visible], pixels[visible]
    edge = _silhouette_distance(scene, cameras, name, (w, h), head_mask(image, params.background_tolerance))
    px = np.clip(np.rint(pixels), 0, [w - 1, h - 1]).astype(int)
    feather = np.clip(edge[px[:, 1], px[:, 0]] / params.feather_px, 0.0, 1.0)
    squareness = np.clip((cosine[seen] - params.min_cosine) / (1 - params.min_cosine), 0.0, 1.0) ** params.cosine_power
    return seen, squareness * _smoothstep(feather), _bilinear_at(image, pixels)


def _bilinear_at(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(n, 3) float colours of `image` at (n, 2) pixel positions (bilinear, edges clamped);
    the points go through cv2.remap as rows of 1,024 (it takes maps under 32,767 wide)."""
    n = len(pixels)
    rows = -(-n // 1024)
    maps = np.zeros((rows * 1024, 2), np.float32)
    maps[:n] = pixels
    maps = maps.reshape(rows, 1024, 2)
    sampled = cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1, image.shape[2])[:n].astype(float)


def head_mask(image: np.ndarray, tolerance: float) -> np.ndarray:
    """(h, w) bool: the pixels of `image` (h, w, 3) uint8 that are not background. The
    background is the border's median colour: the pixels within `tolerance` of it (largest
    channel difference, RGB levels) that join the image border through such pixels, so a
    highlight on the face in the background's colour stays head. A border of no single
    colour leaves little or nothing out."""
    frame = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    background = np.median(frame, axis=0)
    alike = cv2.inRange(image, background - tolerance, background + tolerance)  # every channel within
    _, labels = cv2.connectedComponents(alike, connectivity=4)
    background_label = np.zeros(labels.max() + 1, bool)
    border = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    background_label[border[border > 0]] = True
    return ~background_label[labels]


def _silhouette_distance(scene, cameras: Cameras, name: str, size, head: np.ndarray, step: int = 4) -> np.ndarray:
    """Each pixel's distance (px) to the edge of the silhouette in view `name`, where the
    silhouette is the mesh's and the photo's `head` mask's (h, w) bool together. The mesh's
    is cast through every `step`-th pixel only (the feather it serves is many pixels wide)
    and scaled up; the distance transform runs at full resolution, so that no pixel outside
    the photo's head gets a distance above zero. Where the photo's mask leaves out half the
    mesh's silhouette or more, its border was no background and the mesh's alone is used."""
    w, h = size
    view = cameras.views[name]
    u, v = np.meshgrid(np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float))
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    directions = pixels @ (view.R.T @ np.linalg.inv(cameras.K)).T
    origins = np.repeat(view.centre[None], len(directions), 0)
    mask = np.isfinite(scene.cast_rays(float_tensor(np.hstack([origins, directions])))["t_hit"].numpy())
    mesh = cv2.resize(mask.reshape(u.shape).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    both = mesh & head.astype(np.uint8)
    if both.sum() < 0.5 * mesh.sum():  # the "background" covers the head: a photo cropped to the face
        both = mesh
    return cv2.distanceTransform(both, cv2.DIST_L2, 5)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3 - 2 * x)


def _skin(texture: np.ndarray, confidence: np.ndarray, sigmas: float) -> np.ndarray:
    """(size, size) bool: fully seen texels whose colour lies within `sigmas` robust
    standard deviations (1.4826 x the median absolute deviation) of the fully seen
    texels' median, in every channel."""
    seen = confidence >= 1.0
    if not seen.any():
        return seen
    colours = texture[seen]
    median = np.median(colours, axis=0)
    sigma = np.maximum(1.4826 * np.median(np.abs(colours - median), axis=0), 1.0)
    skin = np.zeros_like(seen)
    skin[seen] = (np.abs(colours - median) <= sigmas * sigma).all(axis=1)
    return skin


def _fill_uncovered(texture: np.ndarray, confidence: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Blend each texel with a push-pull fill by (1 - confidence): unseen texels take the
    colour of the nearest `source` texels (bool, the skin), barely seen ones fade into it.
    With no source at all, every seen texel is one."""
    weight = (source if source.any() else confidence > 0).astype(np.float32) * confidence
    levels = [(texture * weight[..., None], weight)]
    while max(levels[-1][1].shape) > 1:  # down to one texel: no region is left without a source
        h, w = levels[-1][1].shape
        half = (max(1, w // 2), max(1, h // 2))
        levels.append(tuple(cv2.resize(a, half, interpolation=cv2.INTER_AREA) for a in levels[-1]))
    fill = levels[-1][0] / np.maximum(levels[-1][1], 1e-6)[..., None]
    for colour, w in reversed(levels[:-1]):
        up = cv2.resize(fill, (w.shape[1], w.shape[0]), interpolation=cv2.INTER_LINEAR)
        c = np.clip(w, 0.0, 1.0)[..., None]
        fill = colour / np.maximum(w, 1e-6)[..., None] * c + up * (1 - c)
    c = confidence[..., None]
    return (texture * c + fill * (1 - c)).astype(np.float32)


def _triangle_uvs(local: np.ndarray, triangles: np.ndarray, y_range) -> np.ndarray:
    """Per-corner (u, v) in Open3D's convention (v up from the texture's bottom row),
    with a triangle that straddles the back seam unwrapped onto one side."""
    theta = np.arctan2(local[:, 0], local[:, 2])
    u = (theta + np.pi) / (2 * np.pi)
    v = (local[:, 1] - y_range[0]) / (y_range[1] - y_range[0])
    tri_u = u[triangles]
    wraps = tri_u.max(axis=1) - tri_u.min(axis=1) > 0.5
    tri_u[wraps] = np.where(tri_u[wraps] < 0.5, tri_u[wraps] + 1.0, tri_u[wraps])
    return np.stack([tri_u.ravel(), v[triangles].ravel()], axis=1)


def _vertex_colours(mesh: o3d.geometry.TriangleMesh, texture: np.ndarray) -> np.ndarray:
    """(n, 3) in [0, 1]: the texture at each vertex's UV (first corner that names it)."""
    triangles = np.asarray(mesh.triangles).ravel()
    uv = np.asarray(mesh.triangle_uvs)
    first = np.zeros(len(mesh.vertices), int)
    first[triangles[::-1]] = np.arange(len(triangles))[::-1]
    size = texture.shape[0]
    x = np.clip(uv[first, 0] % 1.0 * size - 0.5, 0, size - 1).astype(np.float32)
    y = np.clip((1 - uv[first, 1]) * size - 0.5, 0, size - 1).astype(np.float32)
    colours = cv2.remap(texture, x[None], y[None], cv2.INTER_LINEAR)[0]
    return np.clip(colours / 255.0, 0.0, 1.0)
