"""Where a reconstruction's S1 comes from: a features.json given wins; without one the
nine labels are detected; one that lacks labels is completed label by label with
detections (`refine.complete_features`). Each case says what it did, the set is checked
(`sanity.check_s1`, naming the file or the folder); a view left with no labelled point
(no face found there) is left out by the reconstruction."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..errors import InputError
from ..io import Features, read_features
from ..labels import LABELS
from .refine import complete_features, find_landmarks
from .sanity import check_s1, order_violations


def s1_for_photos(photos: dict, path: Path | None, folder: Path,
                  say: Callable[[str], None]) -> Features:
    """The checked S1 set for `photos` {name: (h, w, 3) uint8} from `folder`, with the
    features.json at `path` (None: there is none)."""
    if path is None:
        say(f"[landmarks] no features.json in {folder}: finding the nine landmarks in the photographs")
        features = detect_and_say(photos, say)
    else:
        h, w = next(iter(photos.values())).shape[:2]
        features = _completed(read_features(path, image_size=(w, h), views=list(photos)), photos, path, say)
    check_s1(features, folder if path is None else path)
    return features


def detect_and_say(photos: dict, say: Callable[[str], None]) -> Features:
    """The detected S1 set (`refine.find_landmarks`), with one line on what was found."""
    features, report = find_landmarks(photos)
    missed = f"; no face in {', '.join(report.missed)}" if report.missed else ""
    if report.turned_back:
        missed += (f"; {', '.join(report.turned_back)} left out: the face found there is turned less "
                   f"than the other views put it (a fit of a less turned face)")
    say(f"[landmarks] {features.source['detector']} {features.source['version']}: a face in "
        f"{len(report.found)}/{len(photos)} views, {len(features.points)} labels, "
        f"{sum(map(len, features.points.values()))} points ({sum(report.seconds.values()):.1f} s){missed}")
    return features


def _completed(clicks: Features, photos: dict, path: Path, say) -> Features:
    missing = [label for label in LABELS if label not in clicks.points]
    if not missing:
        return clicks
    try:
        found = detect_and_say(photos, say)
    except InputError as error:
        raise InputError(path, f"too few labels: {', '.join(missing)} missing, and the photographs could not "
                               f"supply them ({error})") from None
    completed, taken = complete_features(clicks, found)
    completed, dropped = without_disordered(completed, taken)
    if taken:
        say(f"[landmarks] {path} lacks {', '.join(taken)}: detected in the photographs; the other labels "
            "are the file's")
    if dropped:
        say(f"[landmarks] left out {len(dropped)} detections out of order with the clicks: "
            + ", ".join(f"{label} in {view}" for label, view in dropped[:4]) + (" ..." if len(dropped) > 4 else ""))
    return completed


def without_disordered(features: Features, detected: list[str]) -> tuple[Features, list]:
    """`features` without the detected points that break a view's order with the others
    (`sanity.order_violations`; seen from above, a hidden chin is detected at the jaw's
    outline, which can lie above the clicked mouth corners): a detection is an estimate,
    a click the user's word. A label keeps two views and half its detections: when more break
    the order, the clicks disagree with the face and the set is left for the sanity check
    to refuse. Returns (features, [(label, view)] left out)."""
    points = {label: dict(per_view) for label, per_view in features.points.items()}
    dropped = []
    while True:
        broken = [(label, view) for view, first, second, _ in order_violations(Features(features.size, points))
                  for label in (first, second) if label in detected]
        if not broken:
            break
        label, view = broken[0]
        left = len(points[label]) - 1
        if left < 2 or 2 * left < len(features.points[label]):
            break
        del points[label][view]
        dropped.append((label, view))
    return Features(features.size, points, features.source), dropped
