"""Stage 6 (paper section 3.3.2, eq. 8-10, classical default): per-frame 6-DoF pose of one object.

The paper runs FoundationPose render-and-compare on mask-gated RGB-D. Here the registration
is geometric: the *observation* (the object's masked depth, back-projected) is aligned with
the *model* (the reconstructed mesh; only what faces the camera under the predicted pose) by
ICP (Open3D): a coarse point-to-plane pass, then fine passes.

- The fine passes register against the model *rendered* through the observation's own pixels
  (Open3D ray casting). Motions point-to-plane ICP cannot observe are handled explicitly
  (the near-null space of its normal equations): sliding along flat faces is fixed from the
  two clouds' centroids (sampled the same way, they differ by the pose error), and the spin
  of a rotationally symmetric object keeps the prediction instead of drifting. This is what
  the paper's "coloured ICP where geometry is weak" is for; it needs texture, this does not.
- At the anchor frame the pose comes from the mesh stage (the mesh was built there); ICP only
  scores it.
- From the anchor we track forwards and backwards (eq. 8), each frame starting from a
  constant-velocity prediction of the previous two poses.
- When tracking fails (ICP fitness below ``min_fitness`` or rmse above ``max_rmse``) the
  frame is re-registered globally: FPFH features + RANSAC (Open3D) against the whole model,
  refined by ICP; the best result (near-ties: the one closest to the prediction) is kept, and the frame is listed in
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
    max_points: int = 1500  #: observed points per frame: masked depth is strided down to about this many
    mask_erosion_px: int = 2  #: masks are eroded first (edge pixels mix object and background depth)
    corr_coarse: float = 0.03  #: ICP correspondence distance, first pass (absorbs the prediction error)
    corr_fine: float = 0.008  #: ICP correspondence distance, second pass; fitness and rmse are measured with it
    icp_iterations: int = 20  #: most iterations per ICP pass
    icp_relative: float = 1e-4  #: an ICP pass stops when fitness and rmse change by less than this (relative)
    render_passes: int = 3  #: centroid + point-to-plane passes against the model rendered at the current pose
    degenerate_ratio: float = 0.05  #: a direction is blind to point-to-plane ICP below this share of normal support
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
        lost = fit < config.min_fitness or err > config.max_rmse
        if lost:
            rereg.append(t)
            candidates = [(T_cam, fit, err)]
            for start in (E @ prev, reg.global_registration(obs)):
                if start is not None:
                    candidates.append(reg.icp(obs, start))
            T_cam, fit, err = _pick(candidates, E @ guess)
        poses[t] = invert_se3(E) @ T_cam
        _orthonormalize(poses[t])
        fitness[t], rmse[t] = fit, err
        if lost:  # the motion broke: do not extrapolate across it
            history[step] = [t]
        else:
            past.append(t)
    return TrackResult(poses, fitness, rmse, sorted(rereg))  # backward frames were appended after forward ones


def _pick(candidates: list[tuple[np.ndarray, float, float]], guess: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The best-fitting (pose, fitness, rmse); near-ties go to the pose closest to the prediction,
    because symmetric objects fit equally well in several poses and motion is smooth."""
    best_fit = max(c[1] for c in candidates)
    close = [c for c in candidates if c[1] >= best_fit - 0.02]

    def turn(c):
        cos = (np.trace(c[0][:3, :3].T @ guess[:3, :3]) - 1) / 2
        return np.arccos(np.clip(cos, -1.0, 1.0)) + np.linalg.norm(c[0][:3, 3] - guess[:3, 3]) / 0.01

    return min(close, key=turn)


def _blind_directions(normals: np.ndarray, ratio: float) -> np.ndarray:
    """(k, 3) unit directions along which point-to-plane ICP has (almost) no grip.

    The translation part of the point-to-plane normal equations is ``sum n n^T``; its
    eigenvectors with eigenvalues under ``ratio`` times the largest are blind (the in-plane
    directions of one flat face, the common edge of two).
    """
    w, v = np.linalg.eigh(normals.T @ normals / max(len(normals), 1))
    return v[:, w < ratio * w.max()].T


def _keep_prediction_where_blind(T_new: np.ndarray, T_pred: np.ndarray, points: np.ndarray, normals: np.ndarray,
                                 radius: float, ratio: float) -> tuple[np.ndarray, bool]:
    """Undo the part of the update ``T_new @ inv(T_pred)`` that point-to-plane ICP cannot observe.

    The update is written as a twist about the points' centroid ``c`` (rotation vector scaled by
    ``radius``, translation of ``c``); the point-to-plane normal matrix of rows
    ``[((p - c) x n) / radius, n]`` has near-null eigenvectors along unobservable motions (the
    spin of a ball or a can, sliding along a box edge), and those components are removed.
    Returns the corrected pose and whether any motion was blind.
    """
    from scipy.spatial.transform import Rotation

    c = points.mean(axis=0)
    J = np.concatenate([np.cross(points - c, normals) / radius, normals], axis=1)
    w, v = np.linalg.eigh(J.T @ J / len(J))
    blind = v[:, w < ratio * w.max()].T
    if not len(blind):
        return T_new, False
    delta = T_new @ invert_se3(T_pred)
    xi = np.concatenate([Rotation.from_matrix(delta[:3, :3]).as_rotvec() * radius,
                         delta[:3, :3] @ c + delta[:3, 3] - c])
    xi -= blind.T @ (blind @ xi)
    R = Rotation.from_rotvec(xi[:3] / radius).as_matrix()
    kept = np.eye(4)
    kept[:3, :3] = R
    kept[:3, 3] = xi[3:] + c - R @ c
    return kept @ T_pred, True


def _orthonormalize(pose: np.ndarray) -> None:
    """Project the rotation block back onto SO(3) in place (chained products drift by ~1e-15 per step)."""
    u, _, vt = np.linalg.svd(pose[:3, :3])
    pose[:3, :3] = u @ vt


@dataclass(frozen=True)
class _Observation:
    """Masked depth of one frame: points (camera frame) and the pixel grid they came from."""

    cloud: object  # open3d.geometry.PointCloud
    K: np.ndarray  # (3, 3)
    stride: int
    box: tuple[np.ndarray, np.ndarray]  # (row, col) of the top-left and bottom-right pixel to render
    eroded: bool  # the mask was eroded by ``mask_erosion_px`` before back-projection
    depth: np.ndarray  # (H, W) the frame's depth, metres
    mask: np.ndarray  # (H, W) bool, the object's (uneroded) mask


class _Registrar:
    """Model point cloud of one mesh plus the Open3D registration calls made against it."""

    def __init__(self, mesh: Mesh, config: TrackConfig):
        self.o3d = require("open3d", "pose tracking")
        self.cv2 = require("cv2", "mask erosion in pose tracking", "opencv-python-headless")
        self.config = config
        self.points, self.normals = sample_surface(mesh, config.model_points, seed=config.seed)
        self.diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
        self.raycaster = self.o3d.t.geometry.RaycastingScene()
        self.raycaster.add_triangles(self.o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                     self.o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        self._fpfh_model = None

    def observe(self, seq, camera: Camera, masks: np.ndarray, t: int) -> _Observation | None:
        """The object's masked depth at frame t (camera frame), or None if unseen."""
        cfg = self.config
        mask = masks[t].astype(np.uint8)
        if not mask.any():
            return None
        is_eroded = False
        if cfg.mask_erosion_px > 0:
            eroded = self.cv2.erode(mask, np.ones((2 * cfg.mask_erosion_px + 1,) * 2, np.uint8))
            if eroded.sum() >= max(cfg.min_observed, mask.sum() // 2):  # thin objects keep their full mask
                mask, is_eroded = eroded, True
        stride = max(1, int(np.sqrt(mask.sum() / cfg.max_points)))
        depth = seq[t].depth
        pts, pix = backproject(depth, camera.K[t], mask > 0, stride=stride)
        if len(pts) < cfg.min_observed:
            return None
        # the pixel box the model is rendered into: the mask's, grown by a quarter for pose error
        lo, hi = pix.min(axis=0), pix.max(axis=0)
        grow = (hi - lo) // 4 + stride
        box = (np.maximum(lo - grow, 0), np.minimum(hi + grow, [camera.height - 1, camera.width - 1]))
        cloud = self.o3d.geometry.PointCloud(self.o3d.utility.Vector3dVector(pts))
        return _Observation(cloud, camera.K[t], stride, box, is_eroded, depth, masks[t].astype(bool))

    def _rendered(self, T_cam: np.ndarray, obs: _Observation):
        """Model surface points (object frame, with normals) seen through the observation's pixel grid from ``T_cam``.

        Sampled like the observation (same pixels, stride, erosion and occlusion), so the two
        clouds' centroids differ only by the pose error.
        """
        o3d = self.o3d
        (r0, c0), (r1, c1) = obs.box
        rows, cols = np.mgrid[r0:r1 + 1:obs.stride, c0:c1 + 1:obs.stride]
        K = obs.K
        d_cam = np.stack([(cols.ravel() - K[0, 2]) / K[0, 0], (rows.ravel() - K[1, 2]) / K[1, 1],
                          np.ones(rows.size)], axis=1)
        cam_to_obj = invert_se3(T_cam)
        d_obj = d_cam @ cam_to_obj[:3, :3].T
        origin = np.broadcast_to(cam_to_obj[:3, 3], d_obj.shape)
        hit = self.raycaster.cast_rays(o3d.core.Tensor(np.concatenate([origin, d_obj], 1).astype(np.float32)))
        t_hit = hit["t_hit"].numpy()
        ok = np.isfinite(t_hit)
        # drop model pixels hidden behind something nearer (another object): the observation lacks them too
        z = (d_cam[:, 2] * t_hit)  # directions have unit camera-Z, so t is the depth
        seen_depth = obs.depth[rows.ravel(), cols.ravel()]
        ok &= ~((seen_depth > 0) & (seen_depth < z - self.config.corr_fine) & ~obs.mask[rows.ravel(), cols.ravel()])
        if obs.eroded:  # shrink the rendered outline as the observed one was, or edges stop pinning the pose
            r = int(np.ceil(self.config.mask_erosion_px / obs.stride))
            grid = ok.reshape(rows.shape).astype(np.uint8)
            ok = self.cv2.erode(grid, np.ones((2 * r + 1,) * 2, np.uint8), borderValue=0).ravel() > 0
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(origin[ok] + t_hit[ok, None] * d_obj[ok]))
        cloud.normals = o3d.utility.Vector3dVector(hit["primitive_normals"].numpy()[ok].astype(np.float64))
        return cloud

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

    def icp(self, obs: _Observation, T_cam: np.ndarray, *, refine: bool = True) -> tuple[np.ndarray, float, float]:
        """Register the observation to the model from ``T_cam`` (object-to-camera, (4, 4)).

        A coarse point-to-plane pass on the camera-facing samples; then ``render_passes`` times:
        render the model through the observation's pixels, shift it by the difference of the
        two centroids along the directions point-to-plane ICP is blind to (both clouds are
        sampled on the same pixel grid, so that difference is the pose error there; elsewhere
        it would also carry the mesh's shape error), and refine point-to-plane.

        Returns the refined pose, and the fitness and inlier rmse against the rendered model at
        ``corr_fine``. With ``refine=False`` the pose is only scored.
        """
        reg = self.o3d.pipelines.registration
        cfg = self.config
        crit = reg.ICPConvergenceCriteria(cfg.icp_relative, cfg.icp_relative, cfg.icp_iterations)
        plane = reg.TransformationEstimationPointToPlane()
        src = obs.cloud
        T_start = T_cam
        if refine:
            # registration maps observed (camera) points into the object frame: the inverse pose
            cam_to_obj = reg.registration_icp(src, self._model(T_cam), cfg.corr_coarse, invert_se3(T_cam), plane,
                                              crit).transformation
            T_cam = invert_se3(np.asarray(cam_to_obj))
            observed_mean = np.asarray(src.points).mean(axis=0)
            for _ in range(cfg.render_passes):
                T_pass = T_cam
                target = self._rendered(T_cam, obs)
                if len(target.points) < cfg.min_observed:
                    break
                cam_to_obj = reg.registration_icp(src, target, cfg.corr_fine, invert_se3(T_cam), plane, crit
                                                  ).transformation
                T_cam = invert_se3(np.asarray(cam_to_obj))
                pts = transform(np.asarray(target.points), T_cam)
                nrm = np.asarray(target.normals) @ T_cam[:3, :3].T
                # what ICP did along motions it cannot see is noise: keep the prediction there
                T_cam, blind6 = _keep_prediction_where_blind(T_cam, T_start, pts, nrm, 0.5 * self.diag,
                                                             cfg.degenerate_ratio)
                blind = _blind_directions(nrm, cfg.degenerate_ratio)
                if len(blind):
                    shift = observed_mean - transform(np.asarray(target.points), T_cam).mean(axis=0)
                    T_cam = T_cam.copy()
                    T_cam[:3, 3] += blind.T @ (blind @ shift)
                moved = np.linalg.norm(T_cam[:3, 3] - T_pass[:3, 3])
                if (not len(blind) and not blind6) or moved < 0.1 * cfg.corr_fine:  # nothing left to fix
                    break
        target = self._rendered(T_cam, obs)
        if len(target.points) == 0:
            return T_cam, 0.0, np.inf
        score = reg.evaluate_registration(src, target, cfg.corr_fine, invert_se3(T_cam))
        rmse = score.inlier_rmse if score.fitness > 0 else np.inf
        return T_cam, float(score.fitness), float(rmse)

    def global_registration(self, obs) -> np.ndarray | None:
        """FPFH + RANSAC of the observation against the whole model; object-to-camera (4, 4) or None."""
        o3d = self.o3d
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
        src = obs.cloud.voxel_down_sample(voxel)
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
