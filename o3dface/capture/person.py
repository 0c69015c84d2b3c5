"""The subject's side: expressions that change from view to view (ICT blendshapes:
talking moves the jaw and lips, blinks close the lids, a smile grows), and an imperfect
turn on a swivel chair (pitch and roll wobble, sway, a turning axis that drifts)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .conditions import CaptureConditions


def expression_weights(conditions: CaptureConditions, names: list[str], n_views: int,
                       rng: np.random.Generator) -> np.ndarray:
    """(n_views, len(names)) blendshape weights in [0, 1], views in turning order; each
    expression from a stream of its own (`rng` spawned), so that the blinks are the same
    with or without talking."""
    talk_rng, blink_rng, smile_rng = rng.spawn(3)
    W = np.zeros((n_views, len(names)))
    column = {name: i for i, name in enumerate(names)}

    def put(name: str, values) -> None:
        if name in column:
            W[:, column[name]] = values

    if "talk" in conditions.expressions:
        put("jawOpen", talk_rng.uniform(0.0, 0.3, n_views))
        put("mouthFunnel", talk_rng.uniform(0.0, 0.25, n_views) * (talk_rng.uniform(size=n_views) < 0.4))
        lower = talk_rng.uniform(0.0, 0.3, n_views)
        put("mouthLowerDown_L", lower)
        put("mouthLowerDown_R", lower)
    if "blink" in conditions.expressions:
        closed = (blink_rng.uniform(size=n_views) < 0.2) * blink_rng.uniform(0.6, 1.0, n_views)
        put("eyeBlink_L", closed)
        put("eyeBlink_R", closed)
    if "smile" in conditions.expressions:
        smile = np.linspace(0.0, smile_rng.uniform(0.3, 0.6), n_views)
        put("mouthSmile_L", smile)
        put("mouthSmile_R", smile)
    return W


def head_motion(conditions: CaptureConditions, n_views: int, head_height: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The head's deviation from a perfect turn, per view in turning order, in camera axes
    about the head's centre: rotations (n, 3, 3), translations (n, 3) in head units, and
    (n, 2) pitch and roll in degrees. The axis drift tilts it linearly from -drift/2 at
    the first view to +drift/2 at the last, in a random direction; the wobble adds
    independent pitch and roll, the sway a translation."""
    s = np.linspace(-0.5, 0.5, n_views) if n_views > 1 else np.zeros(1)
    heading = rng.uniform(0, 2 * np.pi)
    drift = conditions.axis_drift_deg * np.outer(s, [np.cos(heading), np.sin(heading)])
    angles = drift + rng.normal(0.0, conditions.wobble_deg, (n_views, 2))
    rotations = Rotation.from_euler("xz", angles, degrees=True).as_matrix()  # pitch about x, roll about the optical axis
    translations = rng.normal(0.0, conditions.sway * head_height, (n_views, 3))
    return rotations, translations, angles
