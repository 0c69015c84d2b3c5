"""What a subject's page says: for a reconstruction, the 3D view in the head frame, the
photo overlays, the calibration and the stages; for an evaluation against a scan, the
aligned model, Table 1, the surface distances and the error pictures.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from ..io import Cameras, jsonable, read_image
from .html import Picture, SubjectPage, Table, jpeg
from .overlay import OverlayParams, overlays
from .scene import scene_data

PICTURE_SIDE = 1100


def reconstruction_page(result, title: str = "o3dface reconstruction",
                        overlay_params: OverlayParams = OverlayParams()) -> SubjectPage:
    """The page of a `pipeline.Result`: its head, cameras and points shown in the head frame,
    one overlay per photo it holds, and its report's calibration, stages and counts."""
    s1 = np.array(list(result.s1.values())).reshape(-1, 3)
    scene = scene_data(result.mesh, result.head_frame.inverse(), cameras=result.cameras, s1=s1, s2=result.s2)
    report = jsonable(result.report)
    views = list(result.cameras.views)
    measured = {}
    if result.sightings is not None:
        labelled = result.sightings.track < len(s1)
        for i, name in enumerate(views):
            mine = labelled & (result.sightings.view == i)
            measured[name] = (result.sightings.track[mine], result.sightings.xy[mine])
    pictures = overlays(result.mesh, result.cameras, result.photos, s1, measured, overlay_params)
    V, F = np.asarray(result.mesh.vertices), np.asarray(result.mesh.triangles)
    summary = (f"{len(views)} views, {len(s1)} S1 and {len(result.s2)} S2 points, "
               f"a head of {len(V)} vertices and {len(F)} triangles")
    return SubjectPage(title, summary, scene, tuple(pictures),
                       (calibration_table(result.cameras, report), stages_table(report), counts_table(report)))


def evaluation_page(evaluation, model: o3d.geometry.TriangleMesh, model_landmarks: dict[str, np.ndarray],
                    pictures: dict[str, Path], title: str = "o3dface evaluation") -> SubjectPage:
    """The page of an `evaluate.Evaluation`: the model aligned to the scan (its landmarks as
    S1), Table 1, the surface distances, and the pictures `write_evaluation` wrote
    (heat map, histogram, model beside scan)."""
    scene = scene_data(model, evaluation.alignment, s1=np.array(list(model_landmarks.values())).reshape(-1, 3))
    summary = evaluation.summary()
    table = Table("Table 1: mean |dz| per region (normalised, head height 2)",
                  (("region", "mean |dz|", "test points"),
                   *((region, summary["table1_mean_abs_dz"][region], summary["table1_points"][region])
                     for region in summary["table1_mean_abs_dz"])), header=True)
    distances = Table("Face-region surface distances (normalised)",
                      (("direction", "RMS", "mean", "median", "p95", "max"),
                       *((name, *(summary[key][s] for s in ("rms", "mean", "median", "p95", "max")))
                         for name, key in (("scan to model", "scan_to_model"), ("model to scan", "model_to_scan"))),
                       ("Hausdorff", summary["hausdorff"], "", "", "", "")), header=True)
    captions = {"heat_map": "Error heat map: model-to-scan distance on the model (normalised)",
                "histogram": "Model-to-scan distances", "comparison": "The model (top) beside the scan (bottom)"}
    shown = tuple(Picture(captions[name], jpeg(read_image(path), PICTURE_SIDE))
                  for name, path in pictures.items() if name in captions)
    return SubjectPage(title, "the model aligned to the scan by a similarity on the labelled points, then "
                              "a rigid ICP on the face region", scene, (), (table, distances), shown)


def calibration_table(cameras: Cameras, report: dict) -> Table:
    """Focal length, principal point, reprojection error and where the focal length came
    from (with any fallback), from cameras.json's fields and the calibration report, and
    the calibration's warnings (a moving face, a refusal the EXIF replaced, a lens not
    estimated)."""
    K, extra = cameras.K, cameras.extra
    calibration = report.get("calibration") or {}
    rows = [("focal length", f"{K[0, 0]:.2f} px" + ("" if np.isclose(K[0, 0], K[1, 1]) else f" x, {K[1, 1]:.2f} px y")),
            ("principal point", f"({K[0, 2]:.1f}, {K[1, 2]:.1f}) px"),
            ("image size", f"{cameras.size[0]} x {cameras.size[1]}"), ("views", str(len(cameras.views)))]
    if "reprojection_rmse_px" in extra:
        rows.append(("reprojection RMSE", f"{extra['reprojection_rmse_px']:.3f} px"))
    if calibration.get("focal_selfcalib_px") is not None:
        rows.append(("focal from self-calibration", f"{calibration['focal_selfcalib_px']:.2f} px"))
    std = calibration.get("intrinsic_std_px")
    if std and std[0] is not None:
        rows.append(("focal std (1σ)", f"{std[0]:.2f} px"))
    if calibration.get("max_rotation_deg") is not None:
        rows.append(("largest rotation between views", f"{calibration['max_rotation_deg']:.1f}°"))
    for key in ("focal_source", "fallback", "method"):
        value = extra.get(key, report.get(key))
        if value is not None:
            rows.append((key.replace("_", " "), value if isinstance(value, str) else str(value)))
    if "distortion" in extra:
        rows.append(("distortion", str(extra["distortion"])))
    rows += [("warning", text) for text in report.get("warnings") or ()]  # as the console gave them
    return Table("Calibration", tuple(rows))


def stages_table(report: dict) -> Table:
    """Seconds per stage, and whether it was resumed from an earlier run."""
    stages = report.get("stages") or {}
    rows = [("stage", "seconds", "")]
    rows += [(name, float(s.get("seconds", float("nan"))), "resumed" if s.get("resumed") else "")
             for name, s in stages.items()]
    rows.append(("total", float(sum(s.get("seconds", 0.0) for s in stages.values())), ""))
    return Table("Stage times", tuple(rows), header=True)


def counts_table(report: dict) -> Table:
    """The counts the stages reported: points, S2 moved / inserted, quality, texture."""
    rows = [("S1 points", report.get("s1_points", "")), ("S2 points", report.get("s2_points", ""))]
    calibration = report.get("calibration") or {}
    for key, label in (("n_tracks", "tracks"), ("n_observations", "sightings"), ("n_inliers", "inlying sightings")):
        if key in calibration:
            rows.append((label, calibration[key]))
    s2 = (report.get("deformation") or {}).get("s2") or {}
    for key in ("moved", "inserted", "outliers", "rejected_far", "rejected_curvature", "rejected_visibility"):
        if key in s2:
            rows.append((f"S2 {key.replace('_', ' ')}", s2[key]))
    texture = report.get("texture") or {}
    for key in ("views_used", "texels_covered"):
        if key in texture:
            rows.append((f"texture {key.replace('_', ' ')}", texture[key]))
    return Table("Counts", tuple(rows))

