"""The `o3dface` command: one small function per subcommand.

Errors from bad input (`InputError`) or unusable outputs (`OutputError`) print one line,
`o3dface: error: <message>`, and exit with code 2; no traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .errors import InputError, OutputError


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2 like every input error."""

    def error(self, message: str):
        self.exit(2, f"o3dface: error: {message} (see {self.prog} --help)\n")


def main(argv: list[str] | None = None) -> int:
    """Run the command line `argv` (default: sys.argv[1:]); return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from .parallel import one_heap
    one_heap()
    try:
        _check_out(args)
        return args.run(args) or 0
    except (InputError, OutputError) as e:
        print(f"o3dface: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a renderer that timed out or failed
        print(f"o3dface: error: {e}", file=sys.stderr)
        return 1


def _check_out(args) -> None:
    """--out must be writable as what the command makes (a folder, or calibrate's file)
    before any work is done."""
    from .io import check_output_file, check_output_folder
    if getattr(args, "out", None) is not None:
        (check_output_file if getattr(args, "out_is_file", False) else check_output_folder)(args.out)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="o3dface", description="Textured 3D heads from a few uncalibrated photographs.")
    commands = parser.add_subparsers(title="commands", required=True, metavar="COMMAND", parser_class=_Parser)
    for add in (add_demo, add_reconstruct, add_calibrate, add_evaluate, add_synth, add_render, add_landmarks,
                add_batch):
        add(commands)
    return parser


# ---------------------------------------------------------------- demo
def add_demo(commands) -> None:
    p = commands.add_parser("demo", help="the whole job on the bundled sample subject",
                            description="Render the bundled sample's views (9 over +-40 degrees, 1024x1024, "
                                        "0.5 px click noise), reconstruct the head from the images alone, "
                                        "evaluate it against the scan and print Table 1.")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default: demo_out)")
    p.add_argument("--size", default="1024x1024", help="image size WxH in pixels (default: 1024x1024)")
    p.add_argument("--generic", default="dense", help="generic head: coarse or dense (default: dense)")
    p.set_defaults(run=run_demo)


def run_demo(args) -> int:
    from .capture.synth import SynthParams, load_subject, make_dataset
    from .evaluation.scan import table1
    dataset, recon, evaluation = args.out / "dataset", args.out / "reconstruction", args.out / "evaluation"
    say("[demo] rendering the sample subject's views")
    subject = load_subject("sample")
    make_dataset(subject, dataset,
                 SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=parse_size(args.size), seed=0), progress=say)
    say("[demo] reconstructing from the images and clicks alone")
    written = _reconstruct(dataset, dataset / "features.json", args.generic, recon, resume=False)
    say("[demo] evaluating against the scan")
    result, pictures = _evaluate(recon / "head.ply", recon / "landmarks.json", dataset / "scan.ply",
                                 dataset / "landmarks.json", evaluation)
    pictures["textured_comparison"] = _textured_comparison(recon, result, subject, evaluation / "model_and_subject.png")
    print(table1(result))
    for path in (*written.values(), *pictures.values()):
        print(f"wrote {path}")
    return 0


def _textured_comparison(recon: Path, result, subject, path: Path) -> Path:
    """The textured model beside the textured subject, in the subject's frame."""
    import open3d as o3d
    from .evaluation.figures import comparison_sheet
    from .evaluation.scan import face_region
    from .io import read_mesh
    model = read_mesh(recon / "head.obj")
    model.vertices = o3d.utility.Vector3dVector(result.alignment.apply(np.asarray(model.vertices)))
    centre, radius = face_region(subject.landmarks.points, 1.6)
    return comparison_sheet(model, subject.mesh, centre, radius, path)


# ---------------------------------------------------------------- reconstruct
def add_reconstruct(commands) -> None:
    p = commands.add_parser("reconstruct", help="a textured head from uncalibrated photographs",
                            description="Self-calibrate the camera from the photographs in DIR (or DIR/images), "
                                        "reconstruct S1 and S2, deform the generic head and texture it; write "
                                        "head.obj/.ply/.glb, cameras.json, points, report.json, report.html, "
                                        "colmap/ and snapshots.")
    p.add_argument("dir", type=Path, help="folder of photographs (or holding images/)")
    p.add_argument("--features", type=Path, help="features.json with the clicks (default: DIR/features.json; "
                                                 "without one the landmarks are detected, a partial one is completed)")
    p.add_argument("--generic", default="dense", help="generic head: coarse, dense or a mesh path (default: dense)")
    p.add_argument("--out", required=True, type=Path, help="output folder (not inside DIR)")
    p.add_argument("--resume", action="store_true", help="reuse the stages a previous run into --out finished")
    p.add_argument("--no-mouth-interior", dest="mouth_interior", action="store_false",
                   help="leave out the inside of the mouth behind the lips (a face surface only)")
    add_focal_options(p)
    p.set_defaults(run=run_reconstruct)


def add_focal_options(p, sweep: bool = True) -> None:
    """Where the focal length comes from when the views may not pin it down, and the lens."""
    g = p.add_argument_group("focal length", "default: self-calibration")
    known = g.add_mutually_exclusive_group()
    known.add_argument("--focal", type=float, metavar="PX", help="the focal length in pixels, known (held)")
    known.add_argument("--fov", type=float, metavar="DEG", help="the horizontal field of view, known (held)")
    if sweep:
        g.add_argument("--sweep", action="store_true", help="where self-calibration finds no camera, sweep the "
                                                             "field of view, scored by the bundle adjustment (less reliable)")
    p.add_argument_group("lens", "default: a pinhole camera").add_argument(
        "--radial", type=int, choices=(1, 2), default=0, metavar="N",
        help="estimate the lens's radial distortion: 1 (k1) or 2 (k1, k2: for wide fields of view)")


def calibration_params(args, calibration):
    """`calibration` (CalibrationParams) with the focal options of `args`."""
    from dataclasses import replace
    from .lens import check_known_focal
    check_known_focal(args.focal, args.fov, ("--focal", "--fov"))
    return replace(calibration, focal_px=args.focal, fov_deg=args.fov, focal_sweep=args.sweep,
                   radial_terms=args.radial)


def run_reconstruct(args) -> int:
    features = args.features or args.dir / "features.json"
    if args.features is None and not features.is_file():
        features = None
    from dataclasses import replace
    from .pipeline import ReconstructParams
    defaults = ReconstructParams()
    params = replace(defaults, calibration=calibration_params(args, defaults.calibration),
                     mouth_interior=args.mouth_interior)
    written = _reconstruct(args.dir, features, args.generic, args.out, args.resume, params)
    for path in written.values():
        print(f"wrote {path}")
    return 0


def _reconstruct(folder: Path, features: Path | None, generic: str, out: Path, resume: bool, params=None) -> dict:
    """Reconstruct from `folder`'s photos and `features` (None: the landmarks are detected;
    a file lacking labels is completed with detected ones; `landmarks.supply`)."""
    from dataclasses import replace
    from .calib.stage import with_exif_focal
    from .io import image_files, image_folder, load_images, refuse_overwrite
    from .landmarks.supply import s1_for_photos
    from .pipeline import ReconstructParams, reconstruct, write_outputs
    protect = (folder,) if features is None else (folder, features)
    refuse_overwrite(out, protect)
    params = params or ReconstructParams()
    photos = load_images(image_folder(folder))
    # the photographs go on as a dict, read once: their EXIF is read here
    params = replace(params, calibration=with_exif_focal(params.calibration, image_files(image_folder(folder))))
    clicks = s1_for_photos(photos, features, folder, say)
    result = reconstruct(photos, clicks, generic, params=params, cache_dir=out / ".stages",
                         resume=resume, progress=say)
    return write_outputs(result, out, protect)


# ---------------------------------------------------------------- calibrate
def add_calibrate(commands) -> None:
    p = commands.add_parser("calibrate", help="self-calibrate the camera from photographs",
                            description="Features, projective reconstruction, self-calibration and bundle "
                                        "adjustment; writes cameras.json (DESIGN.md schema) and points.ply beside it.")
    p.add_argument("dir", type=Path, help="folder of photographs (or holding images/)")
    p.add_argument("--features", type=Path, help="features.json with the clicks (default: DIR/features.json)")
    p.add_argument("--out", required=True, type=Path, help="cameras.json to write (not inside DIR)")
    p.add_argument("--colmap", action="store_true",
                   help="also run pycolmap on the images (its own SIFT and mapper; SIMPLE_RADIAL with --radial) "
                        "and its mapper on our matches, and compare both with ours")
    p.add_argument("--free-principal-point", action="store_true",
                   help="estimate the principal point too (default: held at the image centre) and report "
                        "how well it is determined")
    add_focal_options(p)
    p.set_defaults(run=run_calibrate, out_is_file=True)


def run_calibrate(args) -> int:
    from dataclasses import replace
    from .calib.calibrate import CalibrationParams
    from .calib.stage import (calibrate_every_view, calibrate_tracks, calibrated_cameras, calibration_warnings,
                              describe_distortion, describe_exif, with_exif_focal)
    from .features.points import FACE_TRACKS, build_tracks
    from .io import (image_files, image_folder, jsonable, load_images, read_features, refuse_overwrite, write_cameras,
                     write_point_cloud)
    settings = calibration_params(args, CalibrationParams())
    if args.free_principal_point:
        settings = replace(settings, bundle=replace(settings.bundle, free_principal_point=True))
    features = args.features or args.dir / "features.json"
    protect = (args.dir, features)
    refuse_overwrite(args.out, protect)
    images = image_folder(args.dir)
    photos = load_images(images)
    size = next(iter(photos.values())).shape[1::-1]
    clicks = read_features(features, image_size=tuple(size), views=list(photos))
    settings = with_exif_focal(settings, image_files(images))
    exif = None if settings.focal_given else settings.fallback_focal_px
    if exif is not None:
        print(describe_exif(settings), file=sys.stderr)

    photos, clicks, tracks, calibration, left_out = calibrate_every_view(
        photos, clicks, lambda photos, clicks: build_tracks(photos, clicks, FACE_TRACKS),
        lambda photos, clicks, tracks: calibrate_tracks(tracks, tuple(size), settings, clicks.detected()),
        lambda line: print(line, file=sys.stderr))
    warnings = calibration_warnings(calibration, exif)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    warnings = left_out + warnings
    cameras = calibrated_cameras(calibration, tracks.views, tuple(size))
    std = calibration.report.intrinsic_std_px
    cameras = replace(cameras, extra={**cameras.extra, "intrinsic_std_px": jsonable(dict(zip(("f", "cx", "cy"), std))),
                                      "warnings": warnings})
    if args.colmap:
        from .calib.colmap import ColmapParams, colmap_calibrate, colmap_from_matches, compare
        lens = "SIMPLE_RADIAL" if args.radial else "SIMPLE_PINHOLE"  # its camera as ours: with a lens when asked
        own = colmap_calibrate(images, tracks.views, params=ColmapParams(camera_model=lens))
        ours_matches = colmap_from_matches(tracks.observations(), tuple(size), tracks.views)
        comparison = {"sift": {**compare(own.cameras, cameras).summary(), "camera_model": lens},
                      "our_matches": compare(ours_matches.cameras, cameras).summary()}
        cameras = replace(cameras, extra={**cameras.extra, "colmap": jsonable(comparison)})
        for name, c in comparison.items():
            print(f"pycolmap ({name}): focal {c['focal_diff_pct']:+.2f}% from ours, relative rotations within "
                  f"{c['relative_rotation_diff_deg_max']:.2f} deg")
    write_cameras(args.out, cameras, protect)
    points = calibration.points[np.isfinite(calibration.points).all(axis=1)]
    write_point_cloud(args.out.with_name("points.ply"), points, protect=protect)
    print(f"K f = {cameras.K[0, 0]:.2f} px (from the {calibration.report.focal_source}; std {std[0]:.1f}), "
          f"principal point ({cameras.K[0, 2]:.1f}, {cameras.K[1, 2]:.1f}) (std {std[1]:.1f}, {std[2]:.1f}; nan: held), {len(cameras.views)} views, "
          f"{len(points)} points, reprojection RMSE {calibration.rmse:.3f} px{describe_distortion(calibration)}")
    print(f"wrote {args.out} and {args.out.with_name('points.ply')}")
    return 0


# ---------------------------------------------------------------- evaluate
def add_evaluate(commands) -> None:
    p = commands.add_parser("evaluate", help="accuracy of a model against a scan (Table 1)",
                            description="Align MODEL to the scan (similarity from the labelled points, then a "
                                        "rigid ICP on the face region, which flatters the error), normalise to "
                                        "head height 2, and write Table 1's depth errors, surface distances, a "
                                        "heat map, a histogram, a model-beside-scan sheet and report.html into --out.")
    p.add_argument("model", type=Path, help="the model mesh (e.g. OUT/head.ply of reconstruct)")
    p.add_argument("--model-landmarks", type=Path, help="the model's landmarks.json (default: beside MODEL)")
    p.add_argument("--scan", required=True, type=Path, help="the ground-truth scan mesh")
    p.add_argument("--landmarks", required=True, type=Path, help="the scan's landmarks.json")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.set_defaults(run=run_evaluate)


def run_evaluate(args) -> int:
    from .evaluation.scan import table1
    result, pictures = _evaluate(args.model, args.model_landmarks or args.model.with_name("landmarks.json"),
                                 args.scan, args.landmarks, args.out)
    print(table1(result))
    for path in pictures.values():
        print(f"wrote {path}")
    return 0


def _evaluate(model_path: Path, model_landmarks: Path, scan_path: Path, scan_landmarks: Path, out: Path):
    from .evaluation.scan import evaluate, write_evaluation
    from .io import read_landmarks, read_mesh
    model, scan = read_mesh(model_path), read_mesh(scan_path)
    model_lm, scan_lm = read_landmarks(model_landmarks), read_landmarks(scan_landmarks)
    result = evaluate(model, model_lm.points, scan, scan_lm.points, scan_lm.head_height,
                      source=f"{model_path} against {scan_path}")
    protect = (model_path, model_landmarks, scan_path, scan_landmarks)
    pictures = write_evaluation(result, model, scan, scan_lm.points, out, protect)
    from .report import evaluation_page, write_subject_report
    page = evaluation_page(result, model, model_lm.points, pictures, title=f"o3dface evaluation of {model_path}")
    pictures["report"] = write_subject_report(out / "report.html", page, protect)
    return result, pictures


def say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ---------------------------------------------------------------- synth
def add_synth(commands) -> None:
    p = commands.add_parser("synth", help="render a synthetic dataset with ground truth",
                            description="Render a head turning about the vertical axis in front of a fixed "
                                        "camera; write images/view_XX.png, cameras.json, features.json, "
                                        "landmarks.json and scan.ply into --out.")
    p.add_argument("--subject", default="sample",
                   help="'sample' (bundled scan), 'ict:SEED' (a new ICT identity), or a folder with "
                        "head.obj, landmarks.json and optionally scan.ply (default: sample)")
    p.add_argument("--views", type=int, default=9, help="number of views (default: 9)")
    p.add_argument("--yaw", type=float, default=40.0, help="yaw spread evenly over [-DEG, +DEG] (default: 40)")
    p.add_argument("--pitch", type=float, default=0.0, help="camera elevation above the face, degrees (default: 0)")
    p.add_argument("--noise", type=float, default=0.0, help="click noise std in pixels (default: 0)")
    p.add_argument("--size", default="640x480", help="image size WxH in pixels (default: 640x480)")
    p.add_argument("--seed", type=int, default=0, help="seed of the click noise and the capture (default: 0)")
    p.add_argument("--out", required=True, type=Path, help="output folder (new, empty, or a previous synth output)")
    add_capture_options(p)
    p.set_defaults(run=run_synth)


def add_capture_options(p) -> None:
    """The conditions of a real capture (o3dface.capture.conditions), each off by default;
    --realism photo turns on a plausible mix, and any option given overrides it."""
    from .capture.conditions import EXPRESSIONS, PRESETS
    g = p.add_argument_group("capture conditions", "photographs rather than exact renders (default: all off)")
    g.add_argument("--realism", choices=sorted(PRESETS), default="plain",
                   help="a preset: 'photo' = room light, clutter, noise 2.5, JPEG 85, slight blur, exposure and white "
                        "balance drift, talking and blinking, a wobbling turn, 2 bad clicks, IMG_NNNN names (default: plain)")
    on = dict(action="store_const", const=True, default=None)
    g.add_argument("--lighting", **on, help="a key light fixed in the room, fill and ambient, specular highlights")
    g.add_argument("--background", choices=("white", "clutter"), help="behind the head: white, or a cluttered room")
    g.add_argument("--sensor-noise", type=float, metavar="GREY", help="noise std at mid-grey, grey levels (shot + read)")
    g.add_argument("--jpeg-quality", type=int, metavar="Q", help="write JPEG files at quality Q (1-100)")
    g.add_argument("--defocus-px", type=float, metavar="PX", help="defocus blur std, pixels")
    g.add_argument("--motion-px", type=float, metavar="PX", help="horizontal motion smear of the head, pixels")
    g.add_argument("--exposure-stops", type=float, metavar="STOPS", help="per-view exposure drift std, stops")
    g.add_argument("--white-balance", type=float, metavar="STD", help="per-view white-balance drift std (log gain)")
    g.add_argument("--distortion", type=_pair, metavar="K1,K2", help="radial lens distortion, written to cameras.json (a negative k1 "
                                                                 "after '=': --distortion=-0.1,0.02)")
    g.add_argument("--texture-scale", type=float, metavar="S", help="skin texture resolution factor (< 1: blurry)")
    g.add_argument("--expressions", type=lambda t: tuple(x for x in t.split(",") if x), metavar="LIST",
                   help=f"comma-separated, changing view to view: {', '.join(EXPRESSIONS)} (ICT subjects)")
    g.add_argument("--wobble-deg", type=float, metavar="DEG", help="per-view pitch and roll wobble std, degrees")
    g.add_argument("--sway", type=float, metavar="F", help="per-view head translation std, x head height")
    g.add_argument("--axis-drift-deg", type=float, metavar="DEG", help="tilt of the turning axis, first to last view")
    g.add_argument("--click-outliers", type=int, metavar="N", help="N clicks moved 10-30 px off")
    g.add_argument("--shuffle-names", **on, help="camera-style names IMG_NNNN, numbered out of turning order")
    g.add_argument("--exif", **on, help="JPEG files carry the 35 mm equivalent focal length in their EXIF, to the "
                                        "millimetre, as cameras write it")


def capture_conditions(args):
    """The CaptureConditions the synth options ask for."""
    from dataclasses import fields
    from .capture.conditions import CaptureConditions, conditions_from
    return conditions_from(args.realism, **{f.name: getattr(args, f.name) for f in fields(CaptureConditions)})


def _pair(text: str) -> tuple[float, float]:
    try:
        k1, k2 = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K1,K2 (two numbers), got {text!r}") from None
    return k1, k2


def run_synth(args) -> int:
    from .capture.synth import SynthParams, load_subject, make_dataset
    params = SynthParams(views=args.views, yaw_deg=args.yaw, pitch_deg=args.pitch, noise_px=args.noise,
                         size=parse_size(args.size), seed=args.seed, capture=capture_conditions(args))
    params.check()
    subject = load_subject(args.subject)
    written = make_dataset(subject, args.out, params, progress=lambda m: print(m, file=sys.stderr, flush=True))
    for what, path in written.items():
        print(f"{what}: {path}")
    return 0


# ---------------------------------------------------------------- render
def add_render(commands) -> None:
    p = commands.add_parser("render", help="lit snapshots of a head mesh",
                            description="Render front, three-quarter and profile views of a mesh in the "
                                        "head frame (Y up, +Z out of the face) into --out as PNGs.")
    p.add_argument("mesh", type=Path, help="mesh file (OBJ with its material and texture, PLY, GLB, ...)")
    p.add_argument("--texture", type=Path, help="texture image to bind to the mesh's UVs")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--size", default="640x640", help="image size WxH in pixels (default: 640x640)")
    p.add_argument("--backend", choices=("auto", "offscreen", "raycast"), default="auto",
                   help="Open3D's offscreen renderer, ray casting, or offscreen with ray casting "
                        "when it times out (default: auto)")
    p.set_defaults(run=run_render)


def run_render(args) -> int:
    from .io import read_mesh
    from .render import SnapshotParams, snapshots
    params = SnapshotParams(size=parse_size(args.size), backend=args.backend)
    mesh = read_mesh(args.mesh, texture=args.texture)
    protect = tuple(p for p in (args.mesh, args.texture) if p is not None)
    for path in snapshots(mesh, args.out, params, protect=protect):
        print(path)
    return 0


# ---------------------------------------------------------------- landmarks
def add_landmarks(commands) -> None:
    p = commands.add_parser("landmarks", help="find the nine S1 landmarks in the photographs (no clicks)",
                            description="Detect the face in every photograph of DIR (or DIR/images) with "
                                        "MediaPipe's face mesh, take the nine labels in the views that see them, "
                                        "refine them by NCC across views, check them, and write features.json "
                                        "with its \"source\".")
    p.add_argument("dir", type=Path, help="folder of photographs (or holding images/)")
    p.add_argument("--out", required=True, type=Path, help="features.json to write (not inside DIR)")
    p.set_defaults(run=run_landmarks)


def run_landmarks(args) -> int:
    from .io import image_folder, load_images, refuse_overwrite, write_features
    from .landmarks import check_s1
    from .landmarks.supply import detect_and_say
    refuse_overwrite(args.out, (args.dir,))
    features = detect_and_say(load_images(image_folder(args.dir)), say)
    check_s1(features, args.dir)
    print(f"wrote {write_features(args.out, features, (args.dir,))}")
    return 0


# ---------------------------------------------------------------- batch
def add_batch(commands) -> None:
    p = commands.add_parser("batch", help="reconstruct many subjects on Dask (laptop or cluster)",
                            description="Reconstruct every subject of INPUT into OUT/<subject>/, one Dask task "
                                        "a subject, evaluating those with a scan; skip subjects finished with "
                                        "the same inputs and parameters; write OUT/summary.csv, summary.json and "
                                        "contact_sheet.png. Exit code 0 when every subject succeeded, 1 otherwise.")
    p.add_argument("input", type=Path, help="folder of subject folders (each as reconstruct takes it, with "
                                            "scan.ply + landmarks.json to evaluate) or a .csv/.json manifest")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://HOST:8786 "
                                       "(default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, help="LocalCluster worker processes (default: CPUs / threads)")
    p.add_argument("--threads-per-worker", type=int, help="LocalCluster threads per worker (default: 1)")
    p.add_argument("--memory-limit", default="auto", help="LocalCluster memory limit a worker, e.g. 4GiB "
                                                          "(default: auto, the machine's memory shared equally)")
    p.add_argument("--generic", default="dense", help="generic head of subjects that name none (default: dense)")
    p.add_argument("--texture-size", type=int, default=1024, help="texture texels a side (default: 1024)")
    p.add_argument("--snapshot-size", type=int, default=480, help="snapshot pixels a side (default: 480)")
    add_focal_options(p, sweep=False)  # for the subjects that give none
    p.set_defaults(run=run_batch)


def run_batch(args) -> int:
    from .batch import BatchParams, SubjectParams, run_batch as run
    params = BatchParams(scheduler=args.scheduler, workers=args.workers,
                         threads_per_worker=args.threads_per_worker or 1, memory_limit=args.memory_limit)
    if args.scheduler and args.threads_per_worker is not None:
        raise InputError("--scheduler", "a running scheduler has its own workers: give no --threads-per-worker with it")
    defaults = SubjectParams(generic=args.generic, texture_size=args.texture_size, snapshot_size=args.snapshot_size,
                             focal_px=args.focal, fov_deg=args.fov, radial_terms=args.radial)
    result = run(args.input, args.out, params, defaults, progress=say)
    for path in result.written.values():
        print(f"wrote {path}")
    return 0 if result.ok else 1


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (w, h); InputError naming --size otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError("--size", f"expected WxH in pixels (e.g. 640x480), got {text!r}")
    w, h = (int(p) for p in parts)
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError("--size", f"each side must be between 16 and 8192 pixels, got {text!r}")
    return w, h
