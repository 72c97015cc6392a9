"""Stage 6 (paper section 3.3.2, eq. 8-10, classical default): per-frame 6-DoF pose of one object.

The paper runs FoundationPose render-and-compare on mask-gated RGB-D. Here the registration
is geometric: the *model* (points sampled on the reconstructed mesh, only those facing the
camera under the predicted pose) is aligned with the *observation* (the object's masked depth,
back-projected) by point-to-plane ICP (Open3D), coarse then fine.

- At the anchor frame the pose comes from the mesh stage (the mesh was built there); ICP only
  scores it.
- From the anchor we track forwards and backwards (eq. 8), each frame starting from a
  constant-velocity prediction of the previous two poses.
- When tracking fails (ICP fitness below ``min_fitness`` or rmse above ``max_rmse``) the
  frame is re-registered globally: FPFH features + RANSAC (Open3D) against the whole model,
  refined by ICP; the better of the two results is kept, and the frame is listed in
  ``TrackResult.reregistered``.
- Frames where the object is not seen keep the last pose (and restart the velocity).

World poses follow eq. 9: ``T_w = inv(E_t) @ T_cam``. Static pose locking (eq. 10) is the
pipeline's decision; :func:`lock_static` does it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ovow.errors import InputError, require
from ovow.progress import progress
from ovow.recon.geometry import backproject, sample_surface, transform
from ovow.scene import Camera, Mesh, invert_se3


@dataclass(frozen=True)
class TrackConfig:
    """Defaults of the tracking stage (lengths in metres)."""

    model_points: int = 3000  #: points sampled on the mesh (object frame) to register
    max_points: int = 2500  #: observed points per frame: masked depth is strided down to about this many
    mask_erosion_px: int = 2  #: masks are eroded first (edge pixels mix object and background depth)
    corr_coarse: float = 0.03  #: ICP correspondence distance, first pass (absorbs the prediction error)
    corr_fine: float = 0.008  #: ICP correspondence distance, second pass; fitness and rmse are measured with it
    icp_iterations: int = 30  #: iterations per ICP pass
    min_fitness: float = 0.6  #: below this fraction of explained observed points, re-register globally
    max_rmse: float = 0.005  #: above this inlier rmse, re-register globally
    min_observed: int = 30  #: fewer valid masked depth pixels than this: the object counts as unseen
    fpfh_voxel_fraction: float = 0.03  #: FPFH down-sampling voxel, fraction of the mesh diagonal (0.05+ confuses box faces)
    ransac_iterations: int = 50000  #: RANSAC trials of the global registration
    seed: int = 0  #: seeds the surface sampling and RANSAC (results are repeatable)


@dataclass(frozen=True)
class TrackResult:
    """Per-frame poses of one object, and how well each frame was explained.

    poses : (T, 4, 4) float64, object-to-world
    fitness : (T,) fraction in [0, 1] of observed points within ``corr_fine`` of the posed model
        (0 where the object is not seen)
    rmse : (T,) metres, inlier rmse of the fine ICP pass (inf where unseen)
    reregistered : frames where tracking failed and global registration ran
    """

    poses: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    reregistered: list[int] = field(default_factory=list)


def lock_static(poses: np.ndarray, anchor: int) -> np.ndarray:
    """Static pose locking (paper eq. 10): every frame gets the anchor pose. Returns (T, 4, 4)."""
    poses = np.asarray(poses, np.float64)
    return np.repeat(poses[anchor][None], len(poses), axis=0)


def track_instance(seq, camera: Camera, masks: np.ndarray, mesh: Mesh, anchor: int, pose_anchor: np.ndarray, *,
                   config: TrackConfig = TrackConfig()) -> TrackResult:
    """Track one object through the sequence from its anchor pose (paper eq. 8-9).

    Parameters
    ----------
    seq : :class:`~ovow.io.sequence.Sequence` with depth (metres)
    camera : :class:`Camera`, ``len(seq)`` frames
    masks : (T, H, W) bool, this object's pixels per frame
    mesh : the object's :class:`Mesh` (object frame)
    anchor : frame where ``pose_anchor`` holds
    pose_anchor : (4, 4) object-to-world at ``anchor``
    config : :class:`TrackConfig`

    Returns
    -------
    :class:`TrackResult`
    """
    T = len(seq)
    masks = np.asarray(masks)
    if masks.shape != (T, seq.height, seq.width):
        raise InputError(f"masks must be (T, H, W) = ({T}, {seq.height}, {seq.width}), got {masks.shape}")
    if camera.n_frames != T:
        raise InputError(f"camera has {camera.n_frames} frames but the sequence has {T}")
    if not 0 <= anchor < T:
        raise InputError(f"anchor frame {anchor} is outside 0..{T - 1}")
    if not getattr(seq, "has_depth", False):
        raise InputError("pose tracking needs depth; this input has none")
    reg = _Registrar(mesh, config)
    poses = np.zeros((T, 4, 4))
    fitness = np.zeros(T)
    rmse = np.full(T, np.inf)
    rereg: list[int] = []
    poses[anchor] = np.asarray(pose_anchor, np.float64)
    obs = reg.observe(seq, camera, masks, anchor)
    if obs is not None:
        _, fitness[anchor], rmse[anchor] = reg.icp(obs, camera.world_to_camera[anchor] @ poses[anchor], refine=False)
    order = [range(anchor + 1, T), range(anchor - 1, -1, -1)]
    frames = progress([t for r in order for t in r], "tracking", total=T - 1)
    history = {+1: [anchor], -1: [anchor]}
    for t in frames:
        step = 1 if t > anchor else -1
        past = history[step]
        prev = poses[past[-1]]
        obs = reg.observe(seq, camera, masks, t)
        if obs is None:  # unseen: hold the pose, forget the velocity
            poses[t] = prev
            history[step] = [t]
            continue
        # constant velocity in world: the last frame-to-frame motion, applied once more
        guess = prev if len(past) < 2 else prev @ invert_se3(poses[past[-2]]) @ prev
        E = camera.world_to_camera[t]
        T_cam, fit, err = reg.icp(obs, E @ guess)
        if fit < config.min_fitness or err > config.max_rmse:
            rereg.append(t)
            candidates = [(T_cam, fit, err)]
            for start in (E @ prev, reg.global_registration(obs)):
                if start is not None:
                    candidates.append(reg.icp(obs, start))
            T_cam, fit, err = _pick(candidates, E @ guess)
        poses[t] = invert_se3(E) @ T_cam
        _orthonormalize(poses[t])
        fitness[t], rmse[t] = fit, err
        if t in rereg:  # the motion broke: do not extrapolate across it
            history[step] = [t]
        else:
            past.append(t)
    return TrackResult(poses, fitness, rmse, sorted(rereg))


def _pick(candidates: list[tuple[np.ndarray, float, float]], guess: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The best-fitting (pose, fitness, rmse); near-ties go to the pose closest to the prediction,
    because symmetric objects fit equally well in several poses and motion is smooth."""
    best_fit = max(c[1] for c in candidates)
    close = [c for c in candidates if c[1] >= best_fit - 0.02]

    def turn(c):
        cos = (np.trace(c[0][:3, :3].T @ guess[:3, :3]) - 1) / 2
        return np.arccos(np.clip(cos, -1.0, 1.0)) + np.linalg.norm(c[0][:3, 3] - guess[:3, 3]) / 0.01

    return min(close, key=turn)


def _orthonormalize(pose: np.ndarray) -> None:
    """Project the rotation block back onto SO(3) in place (chained products drift by ~1e-15 per step)."""
    u, _, vt = np.linalg.svd(pose[:3, :3])
    pose[:3, :3] = u @ vt


class _Registrar:
    """Model point cloud of one mesh plus the Open3D registration calls made against it."""

    def __init__(self, mesh: Mesh, config: TrackConfig):
        self.o3d = require("open3d", "pose tracking")
        self.cv2 = require("cv2", "mask erosion in pose tracking", "opencv-python-headless")
        self.config = config
        self.points, self.normals = sample_surface(mesh, config.model_points, seed=config.seed)
        self.diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
        self._fpfh_model = None

    def observe(self, seq, camera: Camera, masks: np.ndarray, t: int):
        """The object's masked depth at frame t as an Open3D cloud in camera frame, or None if unseen."""
        cfg = self.config
        mask = masks[t].astype(np.uint8)
        if not mask.any():
            return None
        if cfg.mask_erosion_px > 0:
            eroded = self.cv2.erode(mask, np.ones((2 * cfg.mask_erosion_px + 1,) * 2, np.uint8))
            if eroded.sum() >= cfg.min_observed:  # small or thin objects keep their full mask
                mask = eroded
        stride = max(1, int(np.sqrt(mask.sum() / cfg.max_points)))
        pts, _ = backproject(seq[t].depth, camera.K[t], mask > 0, stride=stride)
        if len(pts) < cfg.min_observed:
            return None
        pcd = self.o3d.geometry.PointCloud(self.o3d.utility.Vector3dVector(pts))
        return pcd

    def _model(self, T_cam: np.ndarray | None):
        """Model points in the object frame; with a pose, only those facing that camera."""
        pts, nrm = self.points, self.normals
        if T_cam is not None:
            pc = transform(pts, T_cam)
            facing = np.einsum("ij,ij->i", nrm @ T_cam[:3, :3].T, pc) < 0
            if facing.sum() >= 3 * self.config.min_observed:
                pts, nrm = pts[facing], nrm[facing]
        cloud = self.o3d.geometry.PointCloud(self.o3d.utility.Vector3dVector(pts))
        cloud.normals = self.o3d.utility.Vector3dVector(nrm)
        return cloud

    def icp(self, obs, T_cam: np.ndarray, *, refine: bool = True) -> tuple[np.ndarray, float, float]:
        """Point-to-plane ICP of the observation onto the camera-facing model, from ``T_cam``.

        Returns the refined object-to-camera pose (4, 4), fitness and inlier rmse of the fine pass.
        With ``refine=False`` the pose is only scored.
        """
        reg = self.o3d.pipelines.registration
        cfg = self.config
        model = self._model(T_cam)
        # registration maps observed (camera) points into the object frame: the inverse pose
        cam_to_obj = invert_se3(T_cam)
        method = reg.TransformationEstimationPointToPlane()
        crit = reg.ICPConvergenceCriteria(max_iteration=cfg.icp_iterations)
        if refine:
            for corr in (cfg.corr_coarse, cfg.corr_fine):
                cam_to_obj = reg.registration_icp(obs, model, corr, cam_to_obj, method, crit).transformation
        score = reg.evaluate_registration(obs, model, cfg.corr_fine, cam_to_obj)
        rmse = score.inlier_rmse if score.fitness > 0 else np.inf
        return invert_se3(np.asarray(cam_to_obj)), float(score.fitness), float(rmse)

    def global_registration(self, obs) -> np.ndarray | None:
        """FPFH + RANSAC of the observation against the whole model; object-to-camera (4, 4) or None."""
        o3d = self.o3d
        reg = o3d.pipelines.registration
        voxel = max(self.config.fpfh_voxel_fraction * self.diag, 1e-3)
        o3d.utility.random.seed(self.config.seed)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # no prints from a library
            return self._ransac(obs, voxel)

    def _ransac(self, obs, voxel: float) -> np.ndarray | None:
        o3d = self.o3d
        reg = o3d.pipelines.registration
        if self._fpfh_model is None:
            model = self._model(None).voxel_down_sample(voxel)
            self._fpfh_model = (model, self._features(model, voxel))
        model, model_f = self._fpfh_model
        src = obs.voxel_down_sample(voxel)
        if len(src.points) < 10:
            return None
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        src.orient_normals_towards_camera_location(np.zeros(3))
        result = reg.registration_ransac_based_on_feature_matching(
            src, model, self._features(src, voxel), model_f, True, 1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(self.config.ransac_iterations, 0.999),
        )
        if result.fitness == 0:
            return None
        return invert_se3(np.asarray(result.transformation))

    def _features(self, cloud, voxel: float):
        return self.o3d.pipelines.registration.compute_fpfh_feature(
            cloud, self.o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
