"""The cylindrical texture reproduces a known surface colouring seen by calibrated views."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import InputError
from o3dface.io import Cameras, View
from o3dface.texture import TextureParams, cylindrical_texture
from o3dface.transforms import Similarity

SIZE = 320


def colour_of(points: np.ndarray) -> np.ndarray:
    """A smooth RGB pattern of 3D position, (n, 3) -> (n, 3) in [0, 255]."""
    return np.stack([128 + 100 * np.sin(points[:, 0] / 3), 128 + 100 * np.cos(points[:, 1] / 4),
                     128 + 80 * np.sin((points[:, 0] + points[:, 2]) / 5)], axis=1)


def orbit(yaws_deg, distance=60.0) -> Cameras:
    K = np.array([[500.0, 0, (SIZE - 1) / 2], [0, 500.0, (SIZE - 1) / 2], [0, 0, 1]])
    views = {}
    for i, yaw in enumerate(np.radians(yaws_deg)):
        # The camera looks at the origin from yaw about +Y, OpenCV axes (y down).
        centre = distance * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        z = -centre / distance
        x = np.cross([0.0, -1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        views[f"view_{i:02d}.png"] = View(R, -R @ centre)
    return Cameras((SIZE, SIZE), K, views)


def photograph(mesh, cameras: Cameras, colour=colour_of) -> dict[str, np.ndarray]:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    u, v = np.meshgrid(np.arange(SIZE, dtype=float), np.arange(SIZE, dtype=float))
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    images = {}
    for name, view in cameras.views.items():
        d = pix @ np.linalg.inv(cameras.K).T @ view.R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.hstack([np.repeat(view.centre[None], len(d), 0), d]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        X = view.centre + np.where(np.isfinite(t), t, 0)[:, None] * d
        img = np.where(np.isfinite(t)[:, None], colour(X), 0.0)
        images[name] = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(SIZE, SIZE, 3)
    return images


@pytest.fixture(scope="module")
def textured():
    mesh = o3d.geometry.TriangleMesh.create_sphere(10.0, 60)
    cameras = orbit(np.linspace(-60, 60, 5))
    out, report = cylindrical_texture(mesh, cameras, photograph(mesh, cameras), Similarity.identity(),
                                      TextureParams(size=256))
    return mesh, out, report


def test_vertex_colours_match_the_surface_colouring_where_seen(textured):
    mesh, out, _ = textured
    V = np.asarray(mesh.vertices)
    front = V[:, 2] > 3.0  # well inside the views' coverage
    err = np.abs(np.asarray(out.vertex_colors)[front] * 255 - colour_of(V[front]))
    assert np.median(err) < 3.0 and np.percentile(err, 95) < 10.0


def test_uvs_look_up_the_right_texels(textured):
    mesh, out, _ = textured
    tex = np.asarray(out.textures[0]).astype(float)  # Open3D's layout: row = v * height
    uv = np.asarray(out.triangle_uvs)
    corners = np.asarray(mesh.vertices)[np.asarray(out.triangles).ravel()]
    front = corners[:, 2] > 3.0
    col = np.clip(((uv[front, 0] % 1) * 256).astype(int), 0, 255)
    row = np.clip((uv[front, 1] * 256).astype(int), 0, 255)
    err = np.abs(tex[row, col] - colour_of(corners[front]))
    assert np.median(err) < 6.0


def test_unseen_texels_are_filled_not_black(textured):
    _, out, report = textured
    tex = np.asarray(out.textures[0])
    assert report.texels_filled > 0 and report.texels_covered > 0.2 * tex.shape[0] * tex.shape[1]
    assert (tex.sum(axis=2) == 0).mean() < 0.01


def test_no_seam_between_views(textured):
    """Neighbouring texels across the hand-over between two views differ no more than the
    pattern itself varies."""
    _, out, _ = textured
    tex = np.asarray(out.textures[0]).astype(float)
    band = tex[64:192, 96:160]
    jumps = np.abs(np.diff(band, axis=1)).max()
    assert jumps < 12.0


def test_a_surface_hidden_inside_takes_the_colour_in_front_of_it(textured):
    """A smaller sphere inside the textured one (as the mouth's inside lies behind the
    lips): the outer surface keeps its texture, the inner one takes the colour outside it."""
    mesh, alone, _ = textured
    inner = o3d.geometry.TriangleMesh.create_sphere(6.0, 30)
    both = mesh + inner
    cameras = orbit(np.linspace(-60, 60, 5))
    out, _ = cylindrical_texture(both, cameras, photograph(both, cameras), Similarity.identity(),
                                 TextureParams(size=256))
    n = len(mesh.vertices)
    colours, V = np.asarray(out.vertex_colors) * 255, np.asarray(both.vertices)
    front = V[:n, 2] > 3.0
    assert np.abs(colours[:n][front] - np.asarray(alone.vertex_colors)[front] * 255).max() < 1.0
    inner_front = V[n:, 2] > 2.0
    x, y, z = V[n:][inner_front].T  # the outer sphere's point on the same ray out from the axis
    across = np.sqrt(100.0 - y ** 2) / np.hypot(x, z)
    outside = np.stack([x * across, y, z * across], axis=1)
    assert np.median(np.abs(colours[n:][inner_front] - colour_of(outside))) < 6.0


def test_no_calibrated_image_is_an_input_error():
    mesh = o3d.geometry.TriangleMesh.create_sphere(10.0, 10)
    with pytest.raises(InputError, match="no image has a calibrated camera"):
        cylindrical_texture(mesh, orbit([0.0]), {}, Similarity.identity())


def test_no_texel_takes_the_photos_background_colour():
    """The sample photographed in front of magenta, textured onto its scan grown by 4 %
    (a model that reaches past the photographed head, as a reconstruction may, at the
    top of the head and the ears) with the ground-truth cameras: no texel is magenta
    (blue above green: never so in skin), nor any vertex colour."""
    from o3dface.capture.synth import SynthParams, dataset_cameras, load_subject
    from o3dface.filters.quality import make_mesh
    from o3dface.render import RenderParams, raycast
    from o3dface.texture import head_mask
    subject = load_subject("sample")
    cameras = dataset_cameras(subject.landmarks, subject.scan, SynthParams(views=5, yaw_deg=40, size=(384, 384)))
    magenta = RenderParams((384, 384), background=(1.0, 0.0, 1.0))
    renders = {n: raycast(subject.mesh, cameras.K, v.R, v.t, magenta) for n, v in cameras.views.items()}
    photos = {n: np.clip(np.rint(r.color * 255), 0, 255).astype(np.uint8) for n, r in renders.items()}
    assert all(np.array_equal(head_mask(photos[n], 24.0), r.mask) for n, r in renders.items())
    V = np.asarray(subject.scan.vertices)
    grown = make_mesh(V.mean(0) + 1.04 * (V - V.mean(0)), np.asarray(subject.scan.triangles))
    out, _ = cylindrical_texture(grown, cameras, photos, Similarity.identity(), TextureParams(size=256))
    texture = np.asarray(out.textures[0]).astype(int)
    assert not np.any(texture[..., 2] - texture[..., 1] > 20)
    colours = (np.asarray(out.vertex_colors) * 255).astype(int)
    assert not np.any(colours[:, 2] - colours[:, 1] > 20)


def test_a_photo_cropped_to_the_face_keeps_its_pixels():
    """Photos filled by a surface of one colour: their border is that colour, so all of
    each photo would pass for background; the mesh's silhouette alone is used and the
    texture takes the colour."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(10.0, 60)
    cameras = orbit(np.linspace(-60, 60, 5), distance=20.0)  # the sphere fills every photo
    skin = np.array([180, 120, 90], np.uint8)
    photos = {name: np.broadcast_to(skin, (SIZE, SIZE, 3)).copy() for name in cameras.views}
    out, report = cylindrical_texture(mesh, cameras, photos, Similarity.identity(), TextureParams(size=128))
    assert report.texels_covered > 0.1 * 128 * 128
    np.testing.assert_allclose(np.asarray(out.textures[0]).reshape(-1, 3), np.tile(skin, (128 * 128, 1)), atol=1)


def test_unseen_parts_are_filled_with_skin_not_with_a_feature_beside_them():
    """A skin-coloured sphere with a dark band (hair, a brow) at the edge of what the views
    see: the unseen back takes the skin's colour; the band does not smear into it (it
    did, by 80-134 levels, when every seen texel fed the fill)."""
    skin, dark = np.array([180.0, 120.0, 90.0]), np.array([40.0, 30.0, 30.0])
    band = lambda X: np.where((np.abs(np.degrees(np.arctan2(X[:, 0], X[:, 2])) - 90) < 8)[:, None], dark, skin)
    mesh = o3d.geometry.TriangleMesh.create_sphere(10.0, 60)
    cameras = orbit(np.linspace(-30, 30, 3))
    out, _ = cylindrical_texture(mesh, cameras, photograph(mesh, cameras, band), Similarity.identity(),
                                 TextureParams(size=128))
    texture = np.asarray(out.textures[0]).astype(float)
    azimuth = np.degrees(2 * np.pi * (np.arange(128) + 0.5) / 128 - np.pi)
    back = np.abs(azimuth) > 100                       # past the band: no view sees it
    assert np.abs(texture[32:96, back] - skin).max() < 12
