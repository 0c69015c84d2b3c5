"""What a batch is made of: its subjects, read from a folder of subject folders or a
CSV/JSON manifest, each with the reconstruction settings it asks for.

A subject folder is what `o3dface reconstruct` takes (the photographs in `images/` or
in the folder itself, and `features.json`), plus `scan.ply` and `landmarks.json` when
the subject is to be evaluated. A manifest has one record a subject (a CSV row or an
object of the JSON file's "subjects" list) with the keys `subject`, `images`, and
optionally `features`, `scan`, `landmarks` and the parameters of `SubjectParams`; paths
are relative to the manifest's folder.
"""
from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from ..errors import InputError, SchemaError
from ..io import image_folder

_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_PATH_KEYS = ("images", "features", "scan", "landmarks")


@dataclass(frozen=True)
class SubjectParams:
    """One subject's settings. generic: the generic head ("coarse", "dense" or a mesh
    path); texture_size: texels per side of the texture; snapshot_size: pixels per side
    of each snapshot; max_point_error_px: S2 points reprojected worse than this (pixels)
    are left out of the deformation; focal_px or fov_deg: the camera's focal length in
    pixels or horizontal field of view when known (held; as `--focal`, `--fov`);
    radial_terms: the lens's radial distortion terms to estimate (as `--radial`)."""
    generic: str = "dense"
    texture_size: int = 1024
    snapshot_size: int = 480
    max_point_error_px: float = 2.0
    focal_px: float | None = None
    fov_deg: float | None = None
    radial_terms: int = 0

    def __post_init__(self):
        if not isinstance(self.generic, str) or not self.generic:
            raise InputError("generic", f"expected 'coarse', 'dense' or a mesh path, got {self.generic!r}")
        for name, low, high in (("texture_size", 16, 8192), ("snapshot_size", 16, 4096)):
            value = getattr(self, name)
            if not isinstance(value, int) or not low <= value <= high:
                raise InputError(name, f"must be an integer between {low} and {high}, got {value!r}")
        if not isinstance(self.max_point_error_px, (int, float)) or not 0 < self.max_point_error_px < 1e3:
            raise InputError("max_point_error_px", f"must be a positive number of pixels, got {self.max_point_error_px!r}")
        from ..lens import check_known_focal
        check_known_focal(self.focal_px, self.fov_deg)
        if self.radial_terms not in (0, 1, 2):
            raise InputError("radial_terms", f"must be 0, 1 (k1) or 2 (k1, k2), got {self.radial_terms!r}")

    def reconstruct_params(self):
        """These settings as the pipeline's ReconstructParams (its defaults elsewhere)."""
        from ..pipeline import ReconstructParams
        base = ReconstructParams()
        calibration = replace(base.calibration, focal_px=self.focal_px, fov_deg=self.fov_deg,
                              radial_terms=self.radial_terms)
        return replace(base, generic=self.generic, texture=replace(base.texture, size=self.texture_size),
                       max_point_error_px=float(self.max_point_error_px), calibration=calibration)

    def with_values(self, values: dict, source: str) -> "SubjectParams":
        """A copy with `values` (name -> value or text, as a manifest holds them) set;
        an unknown name or a bad value is an InputError naming `source`."""
        kinds = {f.name: f.type for f in fields(self)}
        changes = {}
        for name, value in values.items():
            if name not in kinds:
                raise SchemaError(source, f"unknown parameter {name!r} (known: {', '.join(kinds)})")
            changes[name] = _parse(value, kinds[name], f"{source}: {name}")
        try:
            return replace(self, **changes)
        except InputError as e:
            raise SchemaError(source, str(e)) from None


@dataclass(frozen=True)
class Subject:
    """One person of a batch: `id` names its output folder; `images` is the folder of its
    photographs, `features` its clicks, `scan` and `landmarks` the ground truth to
    evaluate against (both or neither)."""
    id: str
    images: Path
    features: Path
    scan: Path | None = None
    landmarks: Path | None = None
    params: SubjectParams = field(default_factory=SubjectParams)

    def inputs(self) -> tuple[Path, ...]:
        """Every file or folder the subject reads, for protecting them from writes."""
        return tuple(p for p in (self.images, self.features, self.scan, self.landmarks) if p is not None)


def read_subjects(source: str | Path, defaults: SubjectParams = SubjectParams()) -> list[Subject]:
    """The subjects of a batch: `source` is a folder of subject folders (each non-hidden
    sub-folder is a subject named after it), a .csv or a .json manifest. Subjects keep
    their order (folders sorted by name); ids must be unique."""
    source = Path(source)
    if source.is_dir():
        subjects = _from_folder(source, defaults)
    elif source.suffix.lower() in (".csv", ".json"):
        if not source.is_file():
            raise InputError(source, "manifest not found")
        records = _csv_records(source) if source.suffix.lower() == ".csv" else _json_records(source)
        subjects = [_from_record(r, source, f"{source}: subject {i + 1}", defaults) for i, r in enumerate(records)]
    else:
        raise InputError(source, "expected a folder of subject folders or a .csv/.json manifest")
    if not subjects:
        raise InputError(source, "holds no subjects")
    seen = set()
    for s in subjects:
        if s.id in seen:
            raise InputError(source, f"subject {s.id!r} appears twice")
        seen.add(s.id)
    return subjects


def _from_folder(folder: Path, defaults: SubjectParams) -> list[Subject]:
    if (folder / "features.json").is_file():
        raise InputError(folder, "is one subject (it holds features.json); give the folder that holds the subject folders")
    subjects = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        _check_id(sub.name, folder)
        images = image_folder(sub)
        has_truth = (sub / "scan.ply").is_file() and (sub / "landmarks.json").is_file()
        subjects.append(Subject(sub.name, images, sub / "features.json", sub / "scan.ply" if has_truth else None,
                                sub / "landmarks.json" if has_truth else None, defaults))
    return subjects


def _from_record(record: dict, manifest: Path, where: str, defaults: SubjectParams) -> Subject:
    record = {k.strip(): v for k, v in record.items() if k is not None and v not in (None, "")}
    for key in ("subject", "images"):
        if key not in record:
            raise SchemaError(where, f"missing {key!r}")
    subject_id = str(record.pop("subject"))
    _check_id(subject_id, where)
    paths = {k: manifest.parent / str(record.pop(k)) for k in _PATH_KEYS if k in record}
    if ("scan" in paths) != ("landmarks" in paths):
        raise SchemaError(where, "give both 'scan' and 'landmarks' to evaluate, or neither")
    folder = paths["images"]
    images = image_folder(folder)
    features = paths.get("features", folder / "features.json")
    return Subject(subject_id, images, features, paths.get("scan"), paths.get("landmarks"),
                   defaults.with_values(record, where))


def _csv_records(path: Path) -> list[dict]:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error) as e:
        raise SchemaError(path, f"not a readable CSV file ({e})") from None
    return rows


def _json_records(path: Path) -> list[dict]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SchemaError(path, f"not valid JSON ({e})") from None
    records = doc.get("subjects") if isinstance(doc, dict) else None
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise SchemaError(path, "expected an object with a 'subjects' list of objects")
    return records


def _check_id(subject_id: str, where) -> None:
    if not _ID.fullmatch(subject_id):
        raise InputError(where, f"subject id {subject_id!r} must be letters, digits, '.', '_' or '-' "
                                "(not starting with '.', '_' or '-'), at most 128 characters")


def _parse(value, kind: str, where: str):
    """A manifest value (text in a CSV, JSON in a .json) as the parameter's type (an
    optional number, "float | None", as a number: empty cells never reach here)."""
    kind = kind.removesuffix(" | None")
    try:
        if kind == "int" and not isinstance(value, bool):
            number = float(value)
            if number != int(number):
                raise ValueError
            return int(number)
        if kind == "float" and not isinstance(value, bool):
            return float(value)
        if kind == "str" and isinstance(value, str):
            return value
    except (TypeError, ValueError):
        pass
    raise SchemaError(where, f"expected {'an integer' if kind == 'int' else 'a number' if kind == 'float' else 'text'}, "
                             f"got {value!r}")
