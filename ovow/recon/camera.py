"""Camera stage: intrinsics from the input, extrinsics per frame.

World = the camera frame of frame 0 (OpenCV axes), so ``world_to_camera[0]`` is the
identity; physics assembly later rotates the world so the ground is z = 0.

1. **Static camera, detected** (not assumed): every frame is compared with frame 0 on a
   reduced grid; where both have depth, a pixel is unchanged when its depth and intensity
   agree within the tolerances. A static camera leaves most of the image unchanged (only
   the moving objects differ); a moving one changes almost everything.
2. **Moving camera**: Open3D multi-scale RGB-D odometry (hybrid photometric + geometric)
   of each frame against the current *keyframe*, on background pixels only when a static
   mask is given. Registering against a keyframe rather than the previous frame keeps
   drift from accumulating frame by frame; a new keyframe starts when the overlap
   (fitness) or the baseline says the old one is too far.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ovow.errors import ReconstructionError, require
from ovow.progress import progress
from ovow.scene import Camera, invert_se3, rotation_angle_deg


@dataclass(frozen=True)
class CameraConfig:
    """Defaults of the camera stage (all overridable)."""

    stride: int = 0  #: pixel subsampling for this stage; 0 = automatic (about 160 px on the short side)
    static_share: float = 0.65  #: share of unchanged pixels above which a frame matches frame 0
    depth_tol: float = 0.01  #: m, plus depth_tol_rel * depth: depth agreement of an unchanged pixel
    depth_tol_rel: float = 0.01
    intensity_tol: float = 0.08  #: intensity agreement (0..1) of an unchanged pixel
    depth_max: float = 6.0  #: m; farther readings are ignored by odometry
    keyframe_fitness: float = 0.6  #: below this overlap with the keyframe a new keyframe starts
    keyframe_distance: float = 0.15  #: m of camera travel since the keyframe that starts a new one
    keyframe_angle_deg: float = 15.0  #: deg of camera rotation since the keyframe that starts a new one
    lost_fitness: float = 0.2  #: below this even against the previous frame, the frame is lost (pose held)
    iterations: tuple[int, ...] = field(default=(20, 10, 5))  #: odometry iterations per pyramid level


@dataclass(frozen=True)
class CameraResult:
    """The camera plus what the stage found (recorded in ``scene.meta["recon"]["camera"]``)."""

    camera: Camera
    static: bool  #: True when the camera was detected not to move
    unchanged_share: np.ndarray  #: (T,) share of pixels unchanged w.r.t. frame 0
    fitness: np.ndarray  #: (T,) odometry overlap against the keyframe (1 for a static camera)
    keyframes: list[int]
    lost: list[int]  #: frames whose pose could not be registered (held from the previous frame)

    def report(self) -> dict:
        return {
            "static": self.static,
            "min_unchanged_share": float(self.unchanged_share.min()),
            "keyframes": self.keyframes,
            "lost_frames": self.lost,
            "min_fitness": float(self.fitness.min()),
        }


def auto_stride(width: int, height: int, target: int) -> int:
    """Subsampling step that brings the short image side near ``target`` pixels (at least 1)."""
    return max(1, int(round(min(width, height) / target)))


def scaled_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """(3, 3) intrinsics of an image subsampled as ``image[::stride, ::stride]``."""
    Ks = np.array(K, np.float64)
    Ks[:2] /= stride
    return Ks


def _gray(color: np.ndarray) -> np.ndarray:
    return (color.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0


def track_camera(seq, *, static_mask_fn=None, config: CameraConfig = CameraConfig()) -> CameraResult:
    """Estimate the camera of every frame of ``seq``; see the module docstring.

    Parameters
    ----------
    seq : ovow.io.sequence.Sequence with depth (metres) and intrinsics
    static_mask_fn : callable ``t -> (H, W) bool``, True on pixels of the static background
        (objects that may move excluded); None = use every pixel (odometry is robust to small movers)
    """
    if seq.K is None:
        raise ReconstructionError("the input has no camera intrinsics; give --intrinsics fx,fy,cx,cy or a cam_K.txt")
    T = len(seq)
    K = np.asarray(seq.K, np.float64)
    s = config.stride or auto_stride(seq.width, seq.height, 160)
    Ks = scaled_intrinsics(K, s)
    depths, grays = [], []
    for t in range(T):
        frame = seq[t]
        depth = frame.depth[::s, ::s].astype(np.float32)
        if static_mask_fn is not None:
            depth = np.where(np.asarray(static_mask_fn(t))[::s, ::s], depth, 0.0).astype(np.float32)
        depths.append(depth)
        grays.append(_gray(frame.color[::s, ::s]))
    share = np.ones(T)
    valid0 = depths[0] > 0
    for t in range(1, T):
        both = valid0 & (depths[t] > 0)
        if not both.any():
            share[t] = 0.0
            continue
        d0, dt = depths[0][both], depths[t][both]
        same = (np.abs(dt - d0) < config.depth_tol + config.depth_tol_rel * d0) & (
            np.abs(grays[t][both] - grays[0][both]) < config.intensity_tol
        )
        share[t] = same.mean()
    width, height = seq.width, seq.height
    if share.min() >= config.static_share:
        camera = Camera.static(K, T, width, height)
        return CameraResult(camera, True, share, np.ones(T), [0], [])
    E, fitness, keyframes, lost = _odometry(depths, grays, Ks, config)
    camera = Camera(np.broadcast_to(K, (T, 3, 3)), E, width, height)
    return CameraResult(camera, False, share, fitness, keyframes, lost)


def estimate_camera(seq, static_mask_fn=None, config: CameraConfig = CameraConfig()) -> Camera:
    """The :class:`ovow.Camera` of ``seq`` (world = camera frame 0); see :func:`track_camera`."""
    return track_camera(seq, static_mask_fn=static_mask_fn, config=config).camera


def _odometry(depths, grays, Ks, config: CameraConfig):
    """Keyframe-chained RGB-D odometry. Returns world_to_camera (T, 4, 4), fitness (T,), keyframes, lost."""
    o3d = require("open3d", "RGB-D camera odometry")
    core = o3d.core
    odo = o3d.t.pipelines.odometry
    T = len(depths)
    intr = core.Tensor(Ks)
    criteria = [odo.OdometryConvergenceCriteria(n) for n in config.iterations]
    images = {}

    def rgbd(t):
        if t not in images:
            gray = np.ascontiguousarray(np.repeat(grays[t][..., None], 3, axis=2))
            images[t] = o3d.t.geometry.RGBDImage(
                o3d.t.geometry.Image(core.Tensor(gray)), o3d.t.geometry.Image(core.Tensor(depths[t][..., None]))
            )
        return images[t]

    def register(src, dst, init):
        if not (depths[src] > 0).any() or not (depths[dst] > 0).any():
            return np.eye(4), 0.0
        res = odo.rgbd_odometry_multi_scale(
            rgbd(src), rgbd(dst), intr, core.Tensor(init), 1.0, config.depth_max, criteria, odo.Method.Hybrid
        )
        return res.transformation.numpy(), float(res.fitness)

    E = np.repeat(np.eye(4)[None], T, axis=0)
    fitness = np.ones(T)
    keyframes, lost = [0], []
    key = 0
    rel_prev = np.eye(4)  # frame t-1 -> keyframe, the initial guess for frame t
    for t in progress(range(1, T), "camera odometry", total=T - 1):
        rel, fit = register(t, key, rel_prev)
        too_far = (np.linalg.norm(rel[:3, 3]) > config.keyframe_distance
                   or rotation_angle_deg(rel[:3, :3]) > config.keyframe_angle_deg)
        if (fit < config.keyframe_fitness or too_far) and key != t - 1:
            # the keyframe no longer overlaps enough: the previous frame becomes the keyframe
            key = t - 1
            keyframes.append(key)
            rel, fit = register(t, key, np.eye(4))
        if fit < config.lost_fitness:
            lost.append(t)
            E[t] = E[t - 1]
            rel_prev = E[key] @ invert_se3(E[t])
            fitness[t] = fit
            continue
        # rel maps points of frame t into the keyframe: p_key = rel @ p_t, so E_t = inv(rel) @ E_key
        E[t] = invert_se3(rel) @ E[key]
        fitness[t] = fit
        rel_prev = rel
        if t - 2 != key:  # only the keyframe and the previous frame are needed again
            images.pop(t - 2, None)
    return E, fitness, keyframes, lost
