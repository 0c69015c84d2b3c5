"""Reading and writing the project's files: images, features.json, cameras.json,
landmarks.json and meshes with textures (DESIGN.md, "Data contracts").

Every reader validates what it reads and raises `InputError` naming the file and
what is wrong. Every writer writes atomically (a temporary file in the same folder,
then a rename), so a killed run never leaves a half-written output.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Mapping

import cv2
import numpy as np

from .errors import DegenerateInputError, ImageError, InputError, MeshError, OutputError, SchemaError
from .labels import LABELS
from .lens import bend

if TYPE_CHECKING:  # Open3D loads only where a mesh is read or written: a batch's client never needs it
    import open3d as o3d


# ---------------------------------------------------------------- data types
@dataclass(frozen=True)
class Features:
    """S1: `points[label][view] = (x, y)` in pixels, image `size = (w, h)`. `source` is
    None for clicks, or {"detector": name, "version": v} for detections (with "labels":
    [...] when only those labels were detected and the others clicked)."""
    size: tuple[int, int]
    points: dict[str, dict[str, np.ndarray]]
    source: dict | None = None

    def views(self) -> list[str]:
        return sorted({v for per_view in self.points.values() for v in per_view})

    def detected(self) -> list[str]:
        """The labels a detector found rather than a user clicked (from `source`)."""
        if not self.source or "detector" not in self.source:
            return []
        return [label for label in self.source.get("labels", self.points) if label in self.points]


@dataclass(frozen=True)
class View:
    """One calibrated view: x_cam = R @ X + t (OpenCV axes)."""
    R: np.ndarray
    t: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class Cameras:
    """A calibration: one intrinsic matrix `K` shared by all `views`, image `size = (w, h)`.
    `extra` keeps the optional fields of an estimated calibration (method, residuals)."""
    size: tuple[int, int]
    K: np.ndarray
    views: dict[str, View]
    extra: dict = field(default_factory=dict)

    def projection(self, view: str) -> np.ndarray:
        """The 3x4 matrix P = K [R | t] of `view`."""
        v = self.views[view]
        return self.K @ np.hstack([v.R, v.t[:, None]])

    @property
    def distortion(self) -> tuple[float, float] | None:
        """Radial distortion (k1, k2) from `"distortion": {"model": "radial", "k": [k1, k2]}`, or None."""
        radial = self.extra.get("distortion")
        return None if radial is None else (float(radial["k"][0]), float(radial["k"][1]))

    def project(self, view: str, points: np.ndarray) -> np.ndarray:
        """(n, 3) world points -> (n, 2) pixels in `view` (through the radial distortion,
        when there is one, applied to normalised coordinates before K)."""
        v = self.views[view]
        # einsum: several times faster than BLAS for (n, 3) x (3, 3) products here
        cam = np.einsum("ij,nj->ni", v.R, np.asarray(points, float)) + v.t
        if self.distortion is not None:
            cam = cam * np.column_stack([bend(cam[:, :2] / cam[:, 2:], self.distortion)] * 2 + [np.ones(len(cam))])
        pix = np.einsum("ij,nj->ni", self.K, cam)
        return pix[:, :2] / pix[:, 2:3]


@dataclass(frozen=True)
class Landmarks:
    """3D positions of the labels on a surface, `units` as in the file."""
    points: dict[str, np.ndarray]
    units: str = "scan"
    head_height: float | None = None


# ---------------------------------------------------------------- atomic output
@contextlib.contextmanager
def atomic_path(path: str | Path, protect: tuple[Path, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`.

    `protect` lists inputs that must never be overwritten: naming one is an OutputError.
    """
    path = Path(path)
    refuse_overwrite(path, protect)
    make_output_folder(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes it private; outputs are ordinary files
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def remove_stale_temporaries(folder: str | Path, names) -> None:
    """Delete the temporary files `atomic_path` leaves behind for `names` in `folder`
    when a run is killed mid-write (`.<stem>.<random><suffix>`), before writing anew."""
    for name in names:
        stem, suffix = Path(name).stem, Path(name).suffix
        for stale in Path(folder).glob(f".{stem}.*{suffix}"):
            if stale.is_dir():  # the OBJ writer stages its files in a folder
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)


def refuse_overwrite(path: str | Path, protect) -> None:
    """Raise OutputError when `path` is one of the inputs in `protect`, or inside an input folder."""
    target = Path(path).resolve()
    for p in protect:
        p = Path(p).resolve()
        if target == p or (p.is_dir() and p in target.parents):
            raise OutputError(f"{path}: refusing to write over the input {p}")


def check_output_folder(path: str | Path) -> None:
    """Raise OutputError unless `path` can be an output folder: an existing folder, or
    one that can be made (no part of it is a file). Cheap; the command line runs it on
    --out before any work."""
    path = Path(path)
    _no_file_among(path, (path, *path.parents))


def check_output_file(path: str | Path) -> None:
    """Raise OutputError unless `path` can be written as a file: not a folder, and its
    folder can be made (no part of it is a file)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; name the file to write")
    _no_file_among(path, path.parents)


def _no_file_among(path: Path, parts) -> None:
    """OutputError naming `path` when the first of `parts` (it and its parents, deepest
    first) that exists is not a folder."""
    for part in parts:
        if part.exists():
            if not part.is_dir():
                raise OutputError(f"{path}: exists and is not a folder" if part == path
                                  else f"{path}: {part} exists and is not a folder")
            return


def make_output_folder(path: str | Path) -> Path:
    """`check_output_folder`, then create `path` with its parents."""
    check_output_folder(path)
    Path(path).mkdir(parents=True, exist_ok=True)
    return Path(path)


def write_text(path: str | Path, text: str, protect=()) -> Path:
    with atomic_path(path, protect) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | Path, doc: Mapping, protect=()) -> Path:
    return write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n", protect)


def jsonable(value):
    """Reports -> JSON-ready values: dataclasses and mappings to objects, arrays and
    tuples to lists, numpy scalars to numbers, non-finite floats to null."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.repr}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value


# ---------------------------------------------------------------- images
def resized_pixels(xy, scale) -> np.ndarray:
    """Pixel positions (..., 2) in an image, pixel centres at integers (DESIGN.md), as
    positions in that image resized by `scale` (a number, or (sx, sy))."""
    return (np.asarray(xy, float) + 0.5) * scale - 0.5


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> (h, w, 3) uint8 RGB."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(path, "image file not found")
    if path.stat().st_size == 0:
        raise ImageError(path, "image file is empty (0 bytes)")
    data = np.fromfile(path, dtype=np.uint8)
    if _truncated_png(path, data):
        raise ImageError(path, "PNG file is truncated")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise ImageError(path, "not a decodable image (corrupt or unsupported format)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
#: Photographs' formats OpenCV does not decode: a phone's HEIC, a camera's raw files.
UNREAD_SUFFIXES = (".heic", ".heif", ".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2")


def image_files(folder: str | Path) -> list[Path]:
    """The photographs in `folder` (by their suffix, any case), sorted by name; hidden
    files are not (a Mac's "._IMG_1000.JPG" beside each photograph copied to another
    disk carries the suffix and no image)."""
    return sorted(p for p in Path(folder).iterdir()
                  if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def unread_photographs(folder: str | Path) -> list[Path]:
    """The photographs in `folder` in a format that is not read (`UNREAD_SUFFIXES`) and
    without a readable one of the same name beside them (a camera writing raw and JPEG
    both: the JPEG is read)."""
    readable = {p.stem for p in image_files(folder)}
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in UNREAD_SUFFIXES
                  and not p.name.startswith(".") and p.stem not in readable)


def image_folder(folder: str | Path) -> Path:
    """Where a dataset's photographs are: `folder/images` when there is one, else `folder`."""
    folder = Path(folder)
    return folder / "images" if (folder / "images").is_dir() else folder


EXIF_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff")


def exif_focal_px(paths, tolerance: float = 0.01) -> float | None:
    """The focal length in pixels that the photographs' EXIF gives (COLMAP's reading,
    `pycolmap.Bitmap.exif_focal_length`: the 35 mm equivalent over the diagonal, or the
    focal length in mm with the sensor's size), or None: when the first photograph carries
    none, or the photographs disagree by more than `tolerance` (a zoom moved between
    shots, so no one focal length holds)."""
    files = [Path(p) for p in paths if Path(p).suffix.lower() in EXIF_SUFFIXES]
    if not files:
        return None
    import pycolmap

    def focal(path: Path) -> float | None:
        bitmap = pycolmap.Bitmap.read(str(path), False)
        return None if bitmap is None else bitmap.exif_focal_length()

    first = focal(files[0])
    if first is None:
        return None
    rest = [focal(f) for f in files[1:]]
    if any(f is None or abs(f / first - 1) > tolerance for f in rest):
        return None
    return float(np.median([first, *rest]))


def read_images(paths) -> dict[str, np.ndarray]:
    """Several images of one camera -> {file name: (h, w, 3) uint8}; all must share one size."""
    images = {Path(p).name: read_image(p) for p in paths}
    if not images:
        raise ImageError(None, "no images given")
    first_name, first = next(iter(images.items()))
    for name, image in images.items():
        if image.shape != first.shape:
            raise ImageError(
                next(Path(p) for p in paths if Path(p).name == name),
                f"image is {image.shape[1]}x{image.shape[0]}, but {first_name} is "
                f"{first.shape[1]}x{first.shape[0]}: all views must have one size")
    return images


def load_images(images) -> dict[str, np.ndarray]:
    """A folder, a list of image files or a dict name -> image -> {name: (h, w, 3) uint8}."""
    if isinstance(images, dict):
        return images
    if isinstance(images, (str, Path)):
        folder = Path(images)
        if not folder.is_dir():
            raise InputError(folder, "image folder not found")
        unread = unread_photographs(folder)
        if unread:
            names = ", ".join(p.name for p in unread[:3]) + (f" and {len(unread) - 3} more" if len(unread) > 3 else "")
            raise InputError(folder, f"holds photographs in a format that is not read ({names}): save them as "
                                     f"JPEG or PNG ({', '.join(IMAGE_SUFFIXES)})")
        images = image_files(folder)
        if not images:
            raise InputError(folder, f"holds no images ({', '.join(IMAGE_SUFFIXES)})")
    photos = read_images(images)
    if len(photos) < 3:
        raise DegenerateInputError(Path(images[0]).parent, f"{len(photos)} image(s); self-calibration needs at least 3 views")
    return photos


def write_image(path: str | Path, image: np.ndarray, protect=(), jpeg_quality: int = 95,
                focal_35mm: int | None = None) -> Path:
    """(h, w, 3) RGB (uint8, or float in [0, 1]) -> a PNG/JPEG file (by its suffix;
    JPEG at `jpeg_quality`, 0-100), atomically; a JPEG with `focal_35mm` carries that
    35 mm equivalent focal length (mm) in its EXIF, as cameras write it."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] >= 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR)
    with atomic_path(path, protect) as tmp:
        suffix = Path(path).suffix.lower() or ".png"
        options = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix in (".jpg", ".jpeg") else []
        ok, buf = cv2.imencode(suffix, image, options)
        if not ok:
            raise OutputError(f"{path}: cannot encode an image with this extension")
        data = buf.tobytes()
        if focal_35mm is not None and suffix in (".jpg", ".jpeg"):
            data = data[:2] + _exif_segment(focal_35mm) + data[2:]  # APP1 right after the start of image
        tmp.write_bytes(data)
    return Path(path)


def _exif_segment(focal_35mm: int) -> bytes:
    """A JPEG APP1 segment whose EXIF holds FocalLengthIn35mmFilm (tag 0xA405) alone:
    a little-endian TIFF header, IFD0 pointing to the Exif IFD, and that one entry."""
    ifd0 = struct.pack("<H", 1) + struct.pack("<HHII", 0x8769, 4, 1, 26) + struct.pack("<I", 0)
    exif_ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0xA405, 3, 1, int(focal_35mm), 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + b"II" + struct.pack("<HI", 42, 8) + ifd0 + exif_ifd
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def _truncated_png(path: Path, data: np.ndarray) -> bool:
    """A PNG signature without the closing IEND chunk: OpenCV would decode it partly black."""
    return bytes(data[:8]) == b"\x89PNG\r\n\x1a\n" and bytes(data[-12:]).find(b"IEND") < 0


# ---------------------------------------------------------------- JSON documents
def _load_json(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise SchemaError(path, "file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise SchemaError(path, "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise SchemaError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except ValueError as e:
        raise SchemaError(path, str(e)) from None
    if not isinstance(doc, dict):
        raise SchemaError(path, "expected a JSON object at the top level")
    return doc


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number")


def _number_array(path, where: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SchemaError(path, f"{where}: expected numbers, got {value!r}") from None
    if arr.shape != shape:
        raise SchemaError(path, f"{where}: expected shape {list(shape)}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise SchemaError(path, f"{where}: contains a non-finite number")
    return arr


def _image_size(path, doc) -> tuple[int, int]:
    if "image_size" not in doc:
        raise SchemaError(path, "missing 'image_size' [w, h]")
    w, h = _number_array(path, "image_size", doc["image_size"], (2,))
    if w < 1 or h < 1 or w != int(w) or h != int(h):
        raise SchemaError(path, f"image_size must be two positive integers, got {doc['image_size']}")
    return int(w), int(h)


def read_features(path: str | Path, *, image_size: tuple[int, int] | None = None,
                  views=None) -> Features:
    """features.json -> Features. Checks labels, finiteness, that every click lies in
    the image, and (when given) the image size and that each view is one of `views`."""
    doc = _load_json(path)
    size = _image_size(path, doc)
    if image_size is not None and tuple(image_size) != size:
        raise SchemaError(path, f"image_size {list(size)} does not match the images "
                                f"({image_size[0]}x{image_size[1]})")
    feats = doc.get("features")
    if not isinstance(feats, dict) or not feats:
        raise SchemaError(path, "missing or empty 'features' object")
    known = set(views) if views is not None else None
    points: dict[str, dict[str, np.ndarray]] = {}
    for label, per_view in feats.items():
        if label not in LABELS:
            raise SchemaError(path, f"unknown label {label!r} (known: {', '.join(LABELS)})")
        if not isinstance(per_view, dict):
            raise SchemaError(path, f"features.{label}: expected an object view -> [x, y]")
        if len(per_view) < 2:
            where = f"in {', '.join(per_view)}" if per_view else "in no view"
            raise SchemaError(path, f"label {label!r} is clicked {where} only; each label "
                                    "needs clicks in two views or more (leave it out otherwise)")
        points[label] = {}
        for view, xy in per_view.items():
            where = f"features.{label}.{view}"
            if known is not None and view not in known:
                raise SchemaError(path, f"{where}: no such image")
            p = _number_array(path, where, xy, (2,))
            if not (-0.5 <= p[0] <= size[0] - 0.5 and -0.5 <= p[1] <= size[1] - 0.5):
                raise SchemaError(path, f"{where}: ({p[0]:g}, {p[1]:g}) lies outside the "
                                        f"{size[0]}x{size[1]} image")
            points[label][view] = p
    return Features(size, points, _feature_source(path, doc.get("source"), points))


def _feature_source(path, source, points) -> dict | None:
    """features.json's optional "source": who found the points (absent: clicks)."""
    if source is None:
        return None
    if not (isinstance(source, dict) and isinstance(source.get("detector"), str)
            and isinstance(source.get("version"), str)):
        raise SchemaError(path, f"source: expected {{\"detector\": NAME, \"version\": V}}, got {source!r}")
    labels = source.get("labels")
    if labels is not None and not (isinstance(labels, list) and set(labels) <= set(points)):
        raise SchemaError(path, f"source.labels: expected a list of the file's labels, got {labels!r}")
    return dict(source)


def write_features(path: str | Path, features: Features, protect=()) -> Path:
    doc = {"image_size": list(features.size),
           "features": {label: {v: [float(x) for x in p] for v, p in sorted(per_view.items())}
                        for label, per_view in features.points.items()}}
    if features.source is not None:
        doc["source"] = features.source
    return write_json(path, doc, protect)


def read_cameras(path: str | Path) -> Cameras:
    """cameras.json -> Cameras. Checks shapes, finiteness, that R is a rotation and K upper triangular."""
    doc = _load_json(path)
    size = _image_size(path, doc)
    if doc.get("convention", "opencv") != "opencv":
        raise SchemaError(path, f"convention {doc['convention']!r} is not 'opencv'")
    K = _number_array(path, "K", doc.get("K"), (3, 3))
    if K[2, 2] == 0 or abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SchemaError(path, "K must be upper triangular with positive focal lengths")
    raw_views = doc.get("views")
    if not isinstance(raw_views, dict) or not raw_views:
        raise SchemaError(path, "missing or empty 'views' object")
    views = {}
    for name, pose in raw_views.items():
        if not isinstance(pose, dict):
            raise SchemaError(path, f"views.{name}: expected an object with R and t")
        R = _number_array(path, f"views.{name}.R", pose.get("R"), (3, 3))
        t = _number_array(path, f"views.{name}.t", pose.get("t"), (3,))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise SchemaError(path, f"views.{name}.R is not a rotation matrix")
        views[name] = View(R, t)
    extra = {k: v for k, v in doc.items() if k not in ("image_size", "K", "views", "convention")}
    if "distortion" in extra:
        radial = extra["distortion"]
        if not isinstance(radial, dict) or radial.get("model") != "radial":
            raise SchemaError(path, "distortion must be {\"model\": \"radial\", \"k\": [k1, k2]}")
        _number_array(path, "distortion.k", radial.get("k"), (2,))
    return Cameras(size, K / K[2, 2], views, extra)


def write_cameras(path: str | Path, cameras: Cameras, protect=()) -> Path:
    doc = {"image_size": list(cameras.size), "K": cameras.K.tolist(),
           "views": {n: {"R": v.R.tolist(), "t": v.t.tolist()} for n, v in sorted(cameras.views.items())},
           "convention": "opencv", **cameras.extra}
    return write_json(path, doc, protect)


def read_landmarks(path: str | Path) -> Landmarks:
    """landmarks.json -> Landmarks (3D label positions); labels must be known, values finite."""
    doc = _load_json(path)
    raw = doc.get("landmarks")
    if not isinstance(raw, dict) or not raw:
        raise SchemaError(path, "missing or empty 'landmarks' object")
    points = {}
    for label, xyz in raw.items():
        if label not in LABELS:
            raise SchemaError(path, f"unknown label {label!r} (known: {', '.join(LABELS)})")
        points[label] = _number_array(path, f"landmarks.{label}", xyz, (3,))
    height = doc.get("head_height")
    if height is not None and not (isinstance(height, (int, float)) and math.isfinite(height) and height > 0):
        raise SchemaError(path, f"head_height must be a positive number, got {height!r}")
    return Landmarks(points, str(doc.get("units", "scan")), height)


def write_landmarks(path: str | Path, landmarks: Landmarks, protect=()) -> Path:
    doc = {"units": landmarks.units,
           "landmarks": {k: [float(x) for x in v] for k, v in landmarks.points.items()}}
    if landmarks.head_height is not None:
        doc["head_height"] = float(landmarks.head_height)
    return write_json(path, doc, protect)


# ---------------------------------------------------------------- meshes
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


def read_mesh(path: str | Path, *, texture: str | Path | None = None) -> o3d.geometry.TriangleMesh:
    """A mesh file -> TriangleMesh, validated: triangles present, vertices finite,
    indices in range. `texture` binds an image to the mesh's UVs (a file whose
    material names none, like the sample scan's). Textures are held as Open3D holds
    them, bottom row first (row = v * height); its OBJ reader and writer flip them."""
    import open3d as o3d
    path = Path(path)
    if not path.is_file():
        raise MeshError(path, "mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(path, f"unsupported mesh format {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    if path.stat().st_size == 0:
        raise MeshError(path, "mesh file is empty (0 bytes)")
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    validate_mesh(mesh, path)
    _drop_empty_textures(mesh)
    if texture is not None:
        image = read_image(texture)
        if not mesh.has_triangle_uvs():
            raise MeshError(path, f"has no UVs, so the texture {texture} cannot be bound")
        # Open3D keeps a texture bottom row first (row = v * height), as OpenGL does.
        mesh.textures = [o3d.geometry.Image(np.ascontiguousarray(image[::-1]))]
        mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    return mesh


def validate_mesh(mesh: o3d.geometry.TriangleMesh, source) -> None:
    """Raise MeshError (naming `source`) for an empty mesh, non-finite vertices or bad indices."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(V) == 0:
        raise MeshError(source, "mesh has no vertices (unreadable or empty file)")
    if len(F) == 0:
        raise MeshError(source, "mesh has no triangles")
    if not np.all(np.isfinite(V)):
        bad = int((~np.isfinite(V)).any(axis=1).sum())
        raise MeshError(source, f"{bad} vertices have non-finite coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(source, f"triangle indices out of range [0, {len(V) - 1}]")


def validate_surface(mesh: o3d.geometry.TriangleMesh, source) -> None:
    """Raise MeshError (naming `source`) unless the mesh is a surface the deformation can
    work on: no degenerate or duplicate triangles, edge- and vertex-manifold, oriented."""
    F = np.asarray(mesh.triangles)
    degenerate = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    V = np.asarray(mesh.vertices)
    area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    degenerate |= area <= 1e-12 * max(float(np.ptp(V, axis=0).max()) ** 2, 1e-300)
    if degenerate.any():
        raise MeshError(source, f"{int(degenerate.sum())} degenerate triangles (repeated or collinear corners)")
    duplicates = len(F) - len(np.unique(np.sort(F, axis=1), axis=0))
    if duplicates:
        raise MeshError(source, f"{duplicates} duplicate triangles")
    edges = len(mesh.get_non_manifold_edges(allow_boundary_edges=True))
    if edges:
        raise MeshError(source, f"{edges} non-manifold edges (shared by more than two triangles)")
    if not mesh.is_vertex_manifold():
        raise MeshError(source, "non-manifold vertices (triangle fans that only touch at a corner)")
    directed = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    if len(np.unique(directed, axis=0)) < len(directed):  # a consistent surface uses each directed edge once
        raise MeshError(source, "triangles are not consistently oriented")


def _drop_empty_textures(mesh: o3d.geometry.TriangleMesh) -> None:
    """Open3D's OBJ reader puts an empty texture first (material 0 = no map): drop it
    and renumber the material ids, so `has_textures()` tells the truth."""
    import open3d as o3d
    present = [not t.is_empty() for t in mesh.textures]
    if not present or all(present):
        return
    keep = [i for i, full in enumerate(present) if full]
    new_id = np.zeros(len(present), np.int32)
    new_id[keep] = np.arange(len(keep))
    ids = np.asarray(mesh.triangle_material_ids)
    mesh.textures = [mesh.textures[i] for i in keep]
    if len(ids):
        mesh.triangle_material_ids = o3d.utility.IntVector(new_id[ids])


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh, protect=()) -> Path:
    """Write a mesh atomically; OBJ writes its .mtl and `<stem>_texture.png` beside it,
    GLB embeds the texture."""
    import open3d as o3d
    path = Path(path)
    if path.suffix.lower() == ".obj":
        return _write_obj(path, mesh, protect)
    if path.suffix.lower() == ".glb":
        from .outputs.gltf import glb_bytes
        with atomic_path(path, protect) as tmp:
            tmp.write_bytes(glb_bytes(mesh))
        return path
    with atomic_path(path, protect) as tmp, _errors_only():
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OutputError(f"{path}: the mesh could not be written")
    return path


def _errors_only():
    """Open3D's log held to errors while it writes a format chosen knowingly: its warnings
    say what the format cannot hold (a PLY no texture, an OBJ no triangle normals)."""
    import open3d as o3d
    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def _write_obj(path: Path, mesh, protect) -> Path:
    """OBJ + MTL + texture, each renamed into place; the OBJ last, so it never names a missing
    file. A single texture is encoded here by OpenCV, the OBJ and MTL written by Open3D
    without it and the MTL then given its `map_Kd`: the same files, in half the time (a
    1024² texture took Open3D's PNG writer 0.16 s of the OBJ's 0.29 s, OpenCV 0.02 s)."""
    import open3d as o3d
    refuse_overwrite(path, protect)
    make_output_folder(path.parent)
    single = len(mesh.textures) == 1 and not mesh.textures[0].is_empty()
    with tempfile.TemporaryDirectory(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent) as tmpdir:
        staged = Path(tmpdir) / path.name
        shape = mesh
        if single:  # the same mesh without its texture, which `_add_texture` writes
            shape = o3d.geometry.TriangleMesh(mesh)
            shape.textures = []
        with _errors_only():
            written = o3d.io.write_triangle_mesh(str(staged), shape, write_ascii=True)
        if not written:
            raise OutputError(f"{path}: the mesh could not be written")
        if single:
            _add_texture(Path(tmpdir), path.stem, np.asarray(mesh.textures[0]))
        else:
            _name_textures(Path(tmpdir), path.stem)
        companions = sorted(p for p in Path(tmpdir).iterdir() if p != staged)
        for p in companions:
            refuse_overwrite(path.parent / p.name, protect)
            os.replace(p, path.parent / p.name)
        os.replace(staged, path)
    return path


def _add_texture(folder: Path, stem: str, texture: np.ndarray) -> None:
    """`<stem>_texture.png`, as Open3D's own writer saves it, and its `map_Kd` line in the
    MTL of the one material."""
    (folder / f"{stem}_texture.png").write_bytes(texture_png(texture, folder / stem))
    mtl = folder / f"{stem}.mtl"
    mtl.write_text(mtl.read_text() + f"map_Kd {stem}_texture.png\n")


def texture_png(texture: np.ndarray, source=None) -> bytes:
    """The PNG of a mesh texture as Open3D holds it (bottom row first, RGB): upright."""
    upright = np.ascontiguousarray(texture[::-1])
    if upright.ndim == 3 and upright.shape[2] >= 3:
        upright = cv2.cvtColor(upright[..., :3], cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", upright)
    if not ok:
        raise MeshError(source, "the texture could not be encoded as PNG")
    return data.tobytes()


def _name_textures(folder: Path, stem: str) -> None:
    """Open3D names textures `<stem>_<i>.png`: call a single one `<stem>_texture.png`."""
    images = sorted(folder.glob(f"{stem}_*.png"))
    mtl = folder / f"{stem}.mtl"
    if len(images) != 1 or not mtl.exists():
        return
    images[0].rename(folder / f"{stem}_texture.png")
    mtl.write_text(mtl.read_text().replace(images[0].name, f"{stem}_texture.png"))


def write_point_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, protect=()) -> Path:
    """(n, 3) points (and (n, 3) colours in [0, 1]) -> a binary PLY point cloud, atomically
    (written here, not through Open3D, so that `o3dface calibrate` never loads it)."""
    points = np.asarray(points, float).reshape(-1, 3)
    columns, fields = list(points.T), [(axis, "<f8", "double") for axis in "xyz"]
    if colors is not None:
        colors = np.asarray(colors, float).reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"{len(colors)} colours for {len(points)} points")
        columns += list(np.clip(np.rint(colors * 255), 0, 255).T)
        fields += [(channel, "u1", "uchar") for channel in ("red", "green", "blue")]
    rows = np.rec.fromarrays(columns, dtype=[(name, kind) for name, kind, _ in fields])
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
              + "".join(f"property {ply} {name}\n" for name, _, ply in fields) + "end_header\n")
    with atomic_path(path, protect) as tmp:
        Path(tmp).write_bytes(header.encode("ascii") + rows.tobytes())
    return Path(path)
