"""Many subjects at once: `o3dface batch`, one Dask task a subject, on a laptop's
LocalCluster or any Dask cluster.

    from o3dface.batch import BatchParams, SubjectParams, run_batch
    result = run_batch("subjects/", "out/", BatchParams(workers=2))   # or BatchParams(scheduler="tcp://host:8786")
    result.ok, result.records                                         # OUT/summary.csv, summary.json, contact_sheet.png

Modules: `inputs` (subjects from folders or manifests), `state` (fingerprints and
records: what is finished), `task` (one subject on a worker), `run` (the cluster and the
tasks), `summary` (the closing files).
"""
from .inputs import Subject, SubjectParams, read_subjects
from .run import BatchParams, BatchResult, run_batch

__all__ = ["BatchParams", "BatchResult", "Subject", "SubjectParams", "read_subjects", "run_batch"]
