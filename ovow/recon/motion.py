"""Motion class of an instance (paper section 3.1): static, rigid or deformable.

The paper asks a VLM for the class; here it is measured from the registered motion, which
is what the class means physically:

- **static**: the object's surface, placed by the world-frame pose of each frame (camera
  motion already compensated, eq. 9), stays within ``tau_translation`` of where the anchor
  pose puts it on (almost) every tracked frame. Measuring the *surface* rather than the
  pose's angle matters: a ball or a can "turns" freely about its axis under ICP without
  anything visible moving;
- **deformable**: the object moves but the rigid fit does not explain its points: the
  tracker's residual stays above ``tau_rmse`` on a large share of the tracked frames;
- **rigid**: otherwise.

Robust statistics (a percentile, not the maximum) keep one bad registration from
turning a still object into a mover.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.scene import Motion, invert_se3


@dataclass(frozen=True)
class MotionConfig:
    """Thresholds of the motion classifier (all overridable)."""

    tau_translation: float = 0.01  #: m; world displacement below this counts as not moving
    tau_translation_rel: float = 0.05  #: or this fraction of the object's size, whichever is larger
    tau_rotation_deg: float = 3.0  #: deg; rotation below this counts as not moving
    percentile: float = 90.0  #: of per-frame displacement, so a few failed registrations do not decide
    tau_rmse: float = 0.006  #: m; a rigid fit worse than this on most frames means the shape changes
    deformable_share: float = 0.5  #: share of tracked frames whose residual must exceed tau_rmse
    min_fitness: float = 0.3  #: frames tracked with a lower fitness are not used


@dataclass(frozen=True)
class MotionEvidence:
    """What the class was decided from (recorded in scene.meta)."""

    motion: Motion
    translation: float  #: m, robust world displacement from the anchor pose
    rotation_deg: float  #: deg, robust rotation from the anchor pose
    rmse: float  #: m, median rigid-fit residual over the tracked frames
    frames_used: int


def measure_motion(
    poses: np.ndarray,
    rmse: np.ndarray,
    *,
    anchor: int = 0,
    fitness: np.ndarray | None = None,
    extent: float = 0.0,
    vertices: np.ndarray | None = None,
    config: MotionConfig = MotionConfig(),
) -> MotionEvidence:
    """Measure one instance's motion from its tracked world poses and classify it.

    Parameters
    ----------
    poses : (T, 4, 4) float64, object-to-world per frame (camera motion compensated)
    rmse : (T,) float, metres, rigid registration residual per frame (NaN where not tracked)
    anchor : frame whose pose is the reference (the largest-mask frame)
    fitness : (T,) in [0, 1], share of observed points explained per frame; None = all frames count
    extent : metres, the object's size (bounding-box diagonal); scales the translation threshold
    vertices : (V, 3) object-frame mesh vertices; when given, "moving" means the posed surface
        moves (symmetric objects spinning in place count as static); else pose translation/rotation

    Returns
    -------
    MotionEvidence with ``motion`` and the measured quantities.
    """
    poses = np.asarray(poses, np.float64)
    rmse = np.asarray(rmse, np.float64)
    T = len(poses)
    if poses.shape != (T, 4, 4) or rmse.shape != (T,):
        raise ValueError(f"poses must be (T, 4, 4) and rmse (T,), got {poses.shape} and {rmse.shape}")
    used = np.isfinite(rmse)
    if fitness is not None:
        used &= np.asarray(fitness) >= config.min_fitness
    used[anchor] = True
    rel = invert_se3(poses[anchor]) @ poses[used]
    # the object frame's origin is the mesh centre (mesh stage), so this is the centre's displacement
    shift = np.linalg.norm(poses[used, :3, 3] - poses[anchor, :3, 3], axis=1)
    cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    translation = float(np.percentile(shift, config.percentile))
    rotation = float(np.percentile(angle, config.percentile))
    residual = rmse[used & np.isfinite(rmse)]
    median_rmse = float(np.median(residual)) if residual.size else 0.0
    tau_t = max(config.tau_translation, config.tau_translation_rel * extent)
    if vertices is not None and len(vertices) >= 4:
        moving = _surface_shift(np.asarray(vertices, np.float64), rel, config) > tau_t
    else:
        moving = translation > tau_t or rotation > config.tau_rotation_deg
    if not moving:
        motion = Motion.STATIC
    elif residual.size and np.mean(residual > config.tau_rmse) >= config.deformable_share:
        motion = Motion.DEFORMABLE
    else:
        motion = Motion.RIGID
    return MotionEvidence(motion, translation, rotation, median_rmse, int(used.sum()))


def _surface_shift(vertices: np.ndarray, rel: np.ndarray, config: MotionConfig) -> float:
    """Robust distance (m) between the surface posed at each frame and at the anchor.

    rel : (N, 4, 4) anchor-to-frame motions in the object frame.
    """
    from scipy.spatial import cKDTree

    sample = vertices[np.random.default_rng(0).choice(len(vertices), min(400, len(vertices)), replace=False)]
    tree = cKDTree(vertices)
    shifts = [np.median(tree.query(sample @ R.T + t)[0]) for R, t in zip(rel[:, :3, :3], rel[:, :3, 3])]
    return float(np.percentile(shifts, config.percentile))


def classify_motion(
    poses: np.ndarray,
    rmse: np.ndarray,
    *,
    anchor: int = 0,
    fitness: np.ndarray | None = None,
    extent: float = 0.0,
    vertices: np.ndarray | None = None,
    config: MotionConfig = MotionConfig(),
) -> Motion:
    """The motion class alone; see :func:`measure_motion` for the parameters and the evidence."""
    return measure_motion(poses, rmse, anchor=anchor, fitness=fitness, extent=extent, vertices=vertices,
                          config=config).motion
