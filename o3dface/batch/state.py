"""What a subject's output folder says about it, so a batch run again does only what is
left: `OUT/<subject>/batch.json`, the subject's record, written last by its task and
holding the fingerprint of the inputs and parameters it was made from and the outputs it
wrote. A subject is finished when its record says "done", every output it lists is
there, and its fingerprint is that of the inputs and parameters now.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from .. import __version__
from ..io import image_files, jsonable, write_json
from .inputs import Subject

RECORD = "batch.json"


def fingerprint(subject: Subject) -> str:
    """sha256 of the subject's input files (names and contents: the photographs the
    pipeline reads, features.json, scan and landmarks), its parameters and the toolkit's
    version. A file that is missing counts as such, so it changes the fingerprint too."""
    digest = hashlib.sha256(f"o3dface {__version__}\n{json.dumps(asdict(subject.params), sort_keys=True)}\n".encode())
    images = image_files(subject.images) if subject.images.is_dir() else []
    for role, path in [*(("image", p) for p in images), ("features", subject.features),
                       ("scan", subject.scan), ("landmarks", subject.landmarks)]:
        digest.update(f"{role} {path.name if path else '-'} ".encode())
        digest.update(_file_digest(path) if path is not None and path.is_file() else b"missing")
    return digest.hexdigest()


def read_record(folder: Path) -> dict | None:
    """The record in `folder`, or None when there is none or it cannot be read (a run
    killed before writing it leaves none: the subject is simply not finished)."""
    try:
        record = json.loads((Path(folder) / RECORD).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


def write_record(folder: Path, record: dict, protect=()) -> Path:
    return write_json(Path(folder) / RECORD, jsonable(record), protect)


def finished(folder: Path, subject_fingerprint: str) -> dict | None:
    """The record of a finished, current subject in `folder`, else None."""
    record = read_record(folder)
    if record is None or record.get("status") != "done" or record.get("fingerprint") != subject_fingerprint:
        return None
    outputs = record.get("outputs")
    if not isinstance(outputs, list) or not all((Path(folder) / name).is_file() for name in outputs):
        return None
    return record


def _file_digest(path: Path) -> bytes:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").digest()
