"""Stage 6 (paper section 3.3.2, eq. 8-10, classical default): per-frame 6-DoF pose of one object.

The paper runs FoundationPose render-and-compare on mask-gated RGB-D. Here the registration
is geometric: the *observation* (the object's masked depth, back-projected) is aligned with
the *model* (the reconstructed mesh; only what faces the camera under the predicted pose) by
ICP (Open3D): a coarse point-to-plane pass, then fine passes.

- The fine passes register against the model *rendered* through the observation's own pixels
  (Open3D ray casting). Motions point-to-plane ICP cannot observe are handled explicitly
  (the near-null space of its normal equations): sliding along flat faces is fixed from the
  two clouds' centroids (sampled the same way, they differ by the pose error), and the spin
  of a rotationally symmetric object keeps the prediction instead of drifting.
- Last, the *outline* of the mask pins what depth alone cannot: a book or a tray seen from
  above is one plane to ICP, so its turn in that plane went unseen and the pose drifted with
  a wrong velocity (30-180 deg on the 4d benchmark). Gauss-Newton on the point-to-plane
  residuals together with the rendered silhouette's outline against the observed mask's
  signed distance (:meth:`_Registrar._refine_with_outline`) fixes it; it needs no texture.
- Where geometry leaves a motion unobserved and the mesh is textured (its fused vertex
  colours vary), coloured ICP (Open3D, Park et al. 2017) runs before the outline step: the
  paper's "coloured ICP where geometry is weak". It sees the spin of a mug whose handle is
  out of view. Its steps are capped (``colour_max_turn_deg``), because texture has local
  minima one period away. A re-registered pose that turns more than ``max_turn_deg`` from
  the prediction is taken only when no other candidate is left.
- At the anchor frame the pose comes from the mesh stage (the mesh was built there); ICP only
  scores it.
- From the anchor we track forwards and backwards (eq. 8), each frame starting from a
  constant-velocity prediction of the previous two poses.
- When tracking fails (ICP fitness below ``min_fitness`` or rmse above ``max_rmse``) the
  frame is re-registered globally: FPFH features (Open3D) + a seeded RANSAC against the whole
  model, refined by ICP; among the candidates within ``pick_margin`` of the best fitness the one
  closest to the prediction is kept (a symmetric object fits several poses), and the frame is
  listed in ``TrackResult.reregistered``. Sampling and RANSAC are seeded and single-threaded,
  and the pipeline runs Open3D one thread per call (:mod:`ovow.recon.threads`), which took away
  the spread of ICP's reductions; the outline term's signed distance is SciPy's exact transform,
  because OpenCV's ``DIST_MASK_PRECISE`` gives the same mask distances differing in the last bit
  from call to call, which a track grew into a centimetre where neither geometry nor texture
  decides a motion (suite 4d seeds 9 and 11, still cameras). A track repeats bit for bit.
- Frames where the object is not seen keep the last pose (and restart the velocity).
- A frame that shows the object as the last registered frame did (the same camera, and nearly
  every masked pixel's depth and colour as they were: ``still_share``) keeps that frame's pose
  without registering: a still object under a still camera costs one registration, not one a
  frame. An object that just came to rest is registered until its pose settles; a sensor's depth
  noise changes too many pixels for the rule, and such frames are registered as before.

World poses follow eq. 9: ``T_w = inv(E_t) @ T_cam``. Static pose locking (eq. 10) is the
pipeline's decision; :func:`lock_static` does it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ovow.errors import InputError, require
from ovow.progress import progress
from ovow.recon.geometry import backproject, kabsch, sample_surface, transform
from ovow.recon.threads import open3d_single_threaded
from ovow.scene import Camera, Mesh, invert_se3, rotation_angle_deg


@dataclass(frozen=True)
class TrackConfig:
    """Defaults of the tracking stage (lengths in metres)."""

    model_points: int = 3000  #: points sampled on the mesh (object frame) to register
    #: observed points per frame: masked depth is strided (whole pixels) down to 1-4 times this many. 1500
    #: tracked no better on suite 4d seeds 0-11 without masks and took 1.5 times as long (BENCHMARKS.md)
    max_points: int = 750
    mask_erosion_px: int = 2  #: masks are eroded first (edge pixels mix object and background depth)
    corr_coarse: float = 0.03  #: ICP correspondence distance, first pass (absorbs the prediction error)
    corr_fine: float = 0.008  #: ICP correspondence distance, second pass; fitness and rmse are measured with it
    icp_iterations: int = 20  #: most iterations per ICP pass
    icp_relative: float = 1e-4  #: an ICP pass stops when fitness and rmse change by less than this (relative)
    max_fitness_drop: float = 0.2  #: a fine ICP pass that loses more than this fitness diverged and is undone
    render_passes: int = 1  #: centroid + point-to-plane passes against the model rendered at the current pose (then the outline refinement)
    degenerate_ratio: float = 0.05  #: a direction is blind to point-to-plane ICP below this share of normal support
    min_fitness: float = 0.6  #: below this fraction of explained observed points, re-register globally
    max_rmse: float = 0.005  #: above this inlier rmse, re-register globally
    min_observed: int = 30  #: fewer valid masked depth pixels than this: the object counts as unseen
    colour_geometric: float = 0.968  #: colour ICP's weight of the geometric term (Open3D's default; 1 - it goes to colour)
    colour_iterations: int = 20  #: most coloured-ICP iterations
    colour_max_turn_deg: float = 10.0  #: a coloured-ICP step turning more than this is a slip to another texture period and is dropped
    #: colour ICP runs only on models whose vertex luminance varies at least this much (std, 0-1): red and white
    #: stripes (0.26) pin a spin; two shades of one colour and their shading (0.08-0.18, suite 4d's checkers)
    #: pull it a texture period off more than they pin it (0.04 there: stable 75 -> 92 % without, 27 % faster)
    min_texture: float = 0.2
    silhouette_weight: float = 0.3  #: weight of the mask-outline term against the depth term in the last refinement (0: off)
    silhouette_iterations: int = 2  #: renderings of that refinement (each pairs points and finds the outline anew)
    silhouette_steps: int = 3  #: most Gauss-Newton steps per rendering
    silhouette_huber_px: float = 1.5  #: outline residuals beyond this many pixels count linearly (mask noise)
    silhouette_max_px: float = 12.0  #: outline points farther than this from the observed outline are ignored
    silhouette_rays: int = 12000  #: most rays per outline rendering (the pixel box is strided down to this)
    fpfh_voxel_fraction: float = 0.03  #: FPFH down-sampling voxel, fraction of the mesh diagonal (0.05+ confuses box faces)
    ransac_iterations: int = 50000  #: RANSAC trials of the global registration
    pick_margin: float = 0.05  #: after a re-registration, candidates this close to the best fitness go to the one nearest the prediction
    #: share of the mask's pixels that may change (see below) for a frame to keep the pose of the last registered
    #: frame without registering: a still object under a still camera. Compared with the last registered frame,
    #: not the previous one, so changes under the tolerances cannot add up; 0: every frame is registered. A
    #: sensor's depth noise (1-2 mm) changes most pixels: such frames are registered as before
    still_share: float = 0.01
    still_depth_tol: float = 0.001  #: m; a pixel whose depth moved more than this changed
    still_colour_tol: float = 0.05  #: a pixel whose luminance (0-1) moved more than this changed (a spin colour shows)
    #: m; a registration that moved the pose by less than this (at the object's size) found it at rest: only then
    #: may the next frames keep it. A mover slower than this a frame (1.5 mm/s at 30 fps) lags by up to
    #: ``still_depth_tol`` while held
    still_settle: float = 0.00005
    max_turn_deg: float = 45.0  #: a re-registered pose turning farther than this from the prediction is taken only if no other is left (a frame is 1/30 s: a mug does not flip in one)
    seed: int = 0  #: seeds the surface sampling and RANSAC (see the module notes on repeatability)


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


# Open3D's reductions in a fixed order for any caller, not only the pipeline (which holds the same limit):
# called directly, coloured ICP on a spinning striped cylinder gave median errors of 1.7-2.1 deg run to run
@open3d_single_threaded()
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
    # Tracked poses are what the full refinement converges to; where the mesh is not exact, its outline
    # and its depth disagree a little (a few degrees on a thin bracket), the same in every frame.
    # That disagreement, measured at the anchor, is taken out of every tracked pose: a static
    # object then stays where the depth puts it instead of jumping by it after the anchor.
    bias = np.eye(4)
    obs = reg.observe(seq, camera, masks, anchor)
    if obs is not None:
        E = camera.world_to_camera[anchor]
        _, fitness[anchor], rmse[anchor] = reg.icp(obs, E @ poses[anchor], refine=False)
        if config.silhouette_weight > 0:
            T_full = reg.icp(obs, E @ poses[anchor])[0]
            bias = invert_se3(T_full) @ reg.icp(obs, E @ poses[anchor], outline=False)[0]
            poses[anchor] = invert_se3(E) @ T_full
    order = [range(anchor + 1, T), range(anchor - 1, -1, -1)]
    frames = progress([t for r in order for t in r], "tracking", total=T - 1)
    history = {+1: [anchor], -1: [anchor]}
    # per direction: the last frame posed (registered or kept), the view it was last registered from, whether that
    # registration found the object at rest (``still_settle``; an object that just came to rest is registered
    # until its pose settles), and whether the last frame kept its pose
    last = {+1: (anchor, obs, True, False), -1: (anchor, obs, True, False)}
    for t in frames:
        step = 1 if t > anchor else -1
        past = history[step]
        prev = poses[past[-1]]
        obs = reg.observe(seq, camera, masks, t)
        if obs is None:  # unseen: hold the pose, forget the velocity
            poses[t] = prev
            history[step] = [t]
            continue
        t_last, obs_registered, settled, kept = last[step]
        if settled and t_last == past[-1] and _unchanged(obs, obs_registered, camera, t, t_last, config):
            # a still object under a still camera: the frame shows what the last registered one showed
            poses[t], fitness[t], rmse[t] = prev, fitness[t_last], rmse[t_last]
            past.append(t)
            last[step] = (t, obs_registered, True, True)
            continue
        # constant velocity in world: the last frame-to-frame motion, applied once more
        velocity = np.eye(4) if len(past) < 2 else prev @ invert_se3(poses[past[-2]])
        guess = velocity @ prev
        E = camera.world_to_camera[t]
        T_cam, fit, err = reg.icp(obs, E @ guess, colour=True)
        lost = fit < config.min_fitness or err > config.max_rmse
        if lost:
            rereg.append(t)
            candidates = [(T_cam, fit, err)]
            for start in (E @ prev, reg.global_registration(obs)):
                if start is not None:
                    candidates.append(reg.icp(obs, start, colour=True))
            T_cam, fit, err = _pick(candidates, E @ guess, config.pick_margin, config.max_turn_deg)
        poses[t] = invert_se3(E) @ T_cam
        _orthonormalize(poses[t])
        fitness[t], rmse[t] = fit, err
        moved = np.linalg.norm(poses[t][:3, 3] - prev[:3, 3]) + 0.5 * reg.diag * np.radians(
            rotation_angle_deg(poses[t][:3, :3] @ prev[:3, :3].T))
        last[step] = (t, obs, bool(moved <= config.still_settle), False)
        # the motion broke (lost), or this registration found the motion of all the frames kept before it:
        # neither is one frame's velocity to extrapolate
        if lost or kept:
            history[step] = [t]
        else:
            past.append(t)
    poses = poses @ bias
    poses[anchor] = np.asarray(pose_anchor, np.float64)
    return TrackResult(poses, fitness, rmse, sorted(rereg))  # backward frames were appended after forward ones


def _unchanged(obs: _Observation, ref: _Observation | None, camera: Camera, t: int, t_ref: int,
               config: TrackConfig) -> bool:
    """Whether frame ``t`` shows the object as frame ``t_ref`` did: the same camera, and at most
    ``still_share`` of the mask's pixels changed (in one mask only, or their depth moved by more than
    ``still_depth_tol``, or their luminance by more than ``still_colour_tol``, or they gained or lost
    their depth reading)."""
    if ref is None or config.still_share <= 0:
        return False
    if not (np.array_equal(camera.world_to_camera[t], camera.world_to_camera[t_ref])
            and np.array_equal(camera.K[t], camera.K[t_ref])):
        return False
    both = obs.mask & ref.mask
    d, d_ref = obs.depth[both], ref.depth[both]
    luma = np.abs((obs.colour[both] - ref.colour[both]) @ _LUMA)
    moved = ((d > 0) != (d_ref > 0)) | (np.abs(d - d_ref) > config.still_depth_tol) | (luma > config.still_colour_tol)
    changed = int((obs.mask ^ ref.mask).sum()) + int(moved.sum())
    return changed <= config.still_share * max(int(obs.mask.sum()), 1) and both.sum() >= config.min_observed


def _pick(candidates: list[tuple[np.ndarray, float, float]], guess: np.ndarray, margin: float, max_turn_deg: float
          ) -> tuple[np.ndarray, float, float]:
    """The best-fitting (pose, fitness, rmse); candidates within ``margin`` of the best fitness go to the
    pose closest to the prediction, because symmetric objects fit (almost) equally well in several
    poses, the mesh is only approximate, and motion is smooth. Candidates turned more than
    ``max_turn_deg`` from the prediction count only when all are (a flipped pose of an imperfect
    mesh can fit a little better than the true one)."""
    plausible = [c for c in candidates if rotation_angle_deg(c[0][:3, :3] @ guess[:3, :3].T) <= max_turn_deg]
    candidates = plausible or candidates
    best_fit = max(c[1] for c in candidates)
    close = [c for c in candidates if c[1] >= best_fit - margin]

    def turn(c):
        return np.radians(rotation_angle_deg(c[0][:3, :3] @ guess[:3, :3].T)) + np.linalg.norm(c[0][:3, 3] - guess[:3, 3]) / 0.01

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


#: Rec. 601 luma weights (what Open3D's coloured ICP turns colours into)
_LUMA = np.array([0.299, 0.587, 0.114])


def _bilinear(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``image`` sampled at fractional (rows, cols), inside ``0 .. shape - 1``."""
    r0, c0 = np.floor(rows).astype(int), np.floor(cols).astype(int)
    a, b = rows - r0, cols - c0
    return ((1 - a) * ((1 - b) * image[r0, c0] + b * image[r0, c0 + 1])
            + a * ((1 - b) * image[r0 + 1, c0] + b * image[r0 + 1, c0 + 1]))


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
    colour: np.ndarray  # (H, W, 3) float RGB in [0, 1]
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # what refinements of this frame share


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
        # a textured model lets colour pin what geometry cannot (the spin of a mug whose handle is hidden)
        self.faces = np.asarray(mesh.faces, np.int64)
        self.colours = np.asarray(mesh.vertex_colors[:, :3], np.float64) / 255.0 if mesh.vertex_colors is not None else None
        self.textured = self.colours is not None and float((self.colours @ _LUMA).std()) >= config.min_texture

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
        colour = seq[t].color.astype(np.float64) / 255.0
        cloud = self.o3d.geometry.PointCloud(self.o3d.utility.Vector3dVector(pts))
        cloud.colors = self.o3d.utility.Vector3dVector(colour[pix[:, 0], pix[:, 1]])
        return _Observation(cloud, camera.K[t], stride, box, is_eroded, depth, masks[t].astype(bool), colour)

    def _cast(self, T_cam: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray, colour: bool = False):
        """Ray-cast the model posed at ``T_cam`` through pixels (rows, cols), (N,) each.

        Returns object-frame hit points (N, 3) and normals (N, 3), camera depth (N,),
        whether each ray hit (N,) bool, and with ``colour`` on a textured model the colour there (N, 3), else None.
        """
        o3d = self.o3d
        d_cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(rows.size)], axis=1)
        cam_to_obj = invert_se3(T_cam)
        d_obj = d_cam @ cam_to_obj[:3, :3].T
        origin = np.broadcast_to(cam_to_obj[:3, 3], d_obj.shape)
        hit = self.raycaster.cast_rays(o3d.core.Tensor(np.concatenate([origin, d_obj], 1).astype(np.float32)))
        t_hit = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(t_hit)
        t_hit[~ok] = 0.0
        points = origin + t_hit[:, None] * d_obj
        colours = None
        if colour and self.textured:  # barycentric blend of the hit triangle's vertex colours
            face = self.faces[np.where(ok, hit["primitive_ids"].numpy(), 0).astype(np.int64)]
            uv = hit["primitive_uvs"].numpy().astype(np.float64)
            w = np.stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]], axis=1)
            colours = np.einsum("nk,nkc->nc", w, self.colours[face])
        # directions have unit camera-Z, so t is the depth
        return points, hit["primitive_normals"].numpy().astype(np.float64), t_hit, ok, colours

    def _rendered(self, T_cam: np.ndarray, obs: _Observation, colour: bool = False):
        """Model surface points (object frame, with normals) seen through the observation's pixel grid from ``T_cam``.

        Sampled like the observation (same pixels, stride, erosion and occlusion), so the two
        clouds' centroids differ only by the pose error. With ``colour``, a textured model's points carry colours.
        """
        o3d = self.o3d
        (r0, c0), (r1, c1) = obs.box
        rows, cols = np.mgrid[r0:r1 + 1:obs.stride, c0:c1 + 1:obs.stride]
        points, normals, z, ok, colours = self._cast(T_cam, obs.K, rows.ravel(), cols.ravel(), colour=colour)
        # drop model pixels hidden behind something nearer (another object): the observation lacks them too
        seen_depth = obs.depth[rows.ravel(), cols.ravel()]
        ok &= ~((seen_depth > 0) & (seen_depth < z - self.config.corr_fine) & ~obs.mask[rows.ravel(), cols.ravel()])
        if obs.eroded:  # shrink the rendered outline as the observed one was, or edges stop pinning the pose
            r = int(np.ceil(self.config.mask_erosion_px / obs.stride))
            grid = ok.reshape(rows.shape).astype(np.uint8)
            ok = self.cv2.erode(grid, np.ones((2 * r + 1,) * 2, np.uint8), borderValue=0).ravel() > 0
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[ok]))
        cloud.normals = o3d.utility.Vector3dVector(normals[ok])
        if colours is not None:
            cloud.colors = o3d.utility.Vector3dVector(colours[ok])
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

    def icp(self, obs: _Observation, T_cam: np.ndarray, *, refine: bool = True, outline: bool = True,
            colour: bool = False) -> tuple[np.ndarray, float, float]:
        """Register the observation to the model from ``T_cam`` (object-to-camera, (4, 4)).

        A coarse point-to-plane pass on the camera-facing samples; then ``render_passes`` times:
        render the model through the observation's pixels, shift it by the difference of the
        two centroids along the directions point-to-plane ICP is blind to (both clouds are
        sampled on the same pixel grid, so that difference is the pose error there; elsewhere
        it would also carry the mesh's shape error), and refine point-to-plane.

        Returns the refined pose, and the fitness and inlier rmse against the rendered model at
        ``corr_fine``. With ``refine=False`` the pose is only scored; with ``outline=False`` the
        outline refinement (:meth:`_refine_with_outline`) is left out; with ``colour``, coloured ICP
        (:meth:`_colour_icp`) runs where the geometry left a motion unobserved.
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
            weak = False  # did geometry leave a turn or slide unobserved (the spin of a mug whose handle is hidden)?
            for _ in range(cfg.render_passes):
                T_pass = T_cam
                target = self._rendered(T_cam, obs)
                if len(target.points) < cfg.min_observed:
                    break
                start = reg.evaluate_registration(src, target, cfg.corr_fine, invert_se3(T_cam)).fitness
                fine = reg.registration_icp(src, target, cfg.corr_fine, invert_se3(T_cam), plane, crit)
                # a target of one plane leaves point-to-plane ICP three free motions, and noise can
                # walk it along them, a centimetre per iteration, until nothing pairs up (the demo's
                # box walked 7 m, then re-registered half a turn off): such a pass is undone
                if fine.fitness >= start - cfg.max_fitness_drop:
                    T_cam = invert_se3(np.asarray(fine.transformation))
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
                weak = blind6
                moved = np.linalg.norm(T_cam[:3, 3] - T_pass[:3, 3])
                if (not len(blind) and not blind6) or moved < 0.1 * cfg.corr_fine:  # nothing left to fix
                    break
            if colour and weak and self.textured:
                T_cam = self._colour_icp(obs, T_cam)
            if outline and cfg.silhouette_weight > 0:
                T_cam = self._refine_with_outline(obs, T_cam)
        target = self._rendered(T_cam, obs)
        if len(target.points) == 0:
            return T_cam, 0.0, np.inf
        score = reg.evaluate_registration(src, target, cfg.corr_fine, invert_se3(T_cam))
        rmse = score.inlier_rmse if score.fitness > 0 else np.inf
        return T_cam, float(score.fitness), float(rmse)

    def _colour_icp(self, obs: _Observation, T_cam: np.ndarray) -> np.ndarray:
        """Coloured ICP (Park et al. 2017, Open3D) against the textured model rendered at ``T_cam``.

        Run after the geometric passes, it moves the pose along what geometry leaves free (the
        spin of a mug whose handle is out of view, a box sliding along its face) where the
        texture says so, and leaves it alone elsewhere (its geometric term keeps the fit).
        """
        reg = self.o3d.pipelines.registration
        cfg = self.config
        target = self._rendered(T_cam, obs, colour=True)
        if len(target.points) < cfg.min_observed:
            return T_cam
        crit = reg.ICPConvergenceCriteria(cfg.icp_relative, cfg.icp_relative, cfg.colour_iterations)
        estimation = reg.TransformationEstimationForColoredICP(cfg.colour_geometric)
        try:
            cam_to_obj = reg.registration_colored_icp(obs.cloud, target, cfg.corr_fine, invert_se3(T_cam), estimation,
                                                      crit)
        except RuntimeError:  # Open3D raises when no point pairs lie within corr_fine: nothing to correct
            return T_cam
        T_new = invert_se3(np.asarray(cam_to_obj.transformation))
        # colour has local minima one texture period away: a big step is a slip, not a correction
        turn = rotation_angle_deg(T_new[:3, :3] @ T_cam[:3, :3].T)
        if turn > cfg.colour_max_turn_deg or np.linalg.norm(T_new[:3, 3] - T_cam[:3, 3]) > cfg.corr_fine:
            return T_cam
        return T_new

    def _refine_with_outline(self, obs: _Observation, T_cam: np.ndarray) -> np.ndarray:
        """Gauss-Newton on the depth (point-to-plane) and the mask outline together, from ``T_cam``.

        Point-to-plane ICP cannot see a flat face turn in its own plane (a book or a tray seen
        from above): the fine passes keep the prediction there, and a wrong velocity drifts.
        The mask's outline does see it. Each of ``silhouette_iterations`` renderings takes the
        outline pixels of the model's silhouette that nothing nearer hides, and pairs each
        observed point with the nearest visible rendered one within ``corr_fine``; then up to
        ``silhouette_steps`` Gauss-Newton steps move the pose so that the pairs meet
        point-to-plane and the outline points lie on the observed outline (residual: the
        observed mask's signed distance where they project, in pixels scaled to metres at
        their depth). Both terms are averaged over their points and added with
        ``silhouette_weight``; motions that neither term sees (the spin of a can) are damped
        to zero, so they keep the pose they came with.
        """
        from scipy.spatial import cKDTree
        from scipy.spatial.transform import Rotation

        cfg, cv2, K = self.config, self.cv2, obs.K
        H, W = obs.mask.shape
        (r0, c0), (r1, c1) = obs.box
        lo, sdf, grad_r, grad_c, nearer = self._outline_maps(obs)
        area = (r1 - r0 + 1) * (c1 - c0 + 1)
        step = max(1, int(np.ceil(np.sqrt(area / cfg.silhouette_rays))))
        grid_r, grid_c = np.mgrid[r0:r1 + 1:step, c0:c1 + 1:step]
        shape = grid_r.shape
        rows, cols = grid_r.ravel(), grid_c.ravel()
        border = np.zeros(shape, bool)
        border[1:-1, 1:-1] = True  # silhouette pixels on the box's edge are the box's, not the object's
        border = border.ravel() & (rows > 0) & (cols > 0) & (rows < H - 1) & (cols < W - 1)
        # an outline pixel of the silhouette sits ~1 px inside the outline (the sdf of a mask's edge pixel
        # is -1), and the strided grid puts it (step - 1) / 2 px deeper on average
        target = -(1.0 + (step - 1) / 2.0)
        seen = obs.depth[rows, cols]
        inside = obs.mask[rows, cols]
        nearer = nearer[rows - lo[0], cols - lo[1]]
        observed = np.asarray(obs.cloud.points)
        centre = observed.mean(axis=0)  # turns are about the observed points' centre
        scale = 0.5 * self.diag  # a rotation in radians times this is a motion in metres
        T_cam = T_cam.copy()
        for _ in range(cfg.silhouette_iterations):
            pts, nrm, z, hit, _ = self._cast(T_cam, K, rows, cols)
            grid = hit.reshape(shape).astype(np.uint8)
            edge = hit & border & (cv2.erode(grid, np.ones((3, 3), np.uint8), borderValue=0).ravel() == 0)
            edge &= nearer > z - 2 * cfg.corr_fine
            visible = hit & ~((seen > 0) & (seen < z - cfg.corr_fine) & ~inside)
            if visible.sum() < cfg.min_observed:
                break
            # pairs for the depth term: each observed point and the nearest visible rendered one (object frame)
            dist, idx = cKDTree(transform(pts[visible], T_cam)).query(observed, distance_upper_bound=cfg.corr_fine)
            ok = np.isfinite(dist)
            q_obj, n_obj, p = pts[visible][idx[ok]], nrm[visible][idx[ok]], observed[ok]
            X_obj = pts[edge]
            # Gauss-Newton with these pairs and outline points held (the sdf is looked up again each step)
            steps = 0
            while steps < cfg.silhouette_steps:
                steps += 1
                R = T_cam[:3, :3]
                q, n = transform(q_obj, T_cam), n_obj @ R.T
                J_d = np.concatenate([np.cross(q - centre, n) / scale, n], axis=1)
                r_d = np.einsum("ij,ij->i", n, q - p)
                Hm = J_d.T @ J_d / max(len(J_d), 1)
                g = J_d.T @ r_d / max(len(J_d), 1)
                J_s, r_s, w = self._outline_terms(transform(X_obj, T_cam), K, centre, lo, sdf, grad_r, grad_c, target)
                if len(J_s):
                    Hm = Hm + cfg.silhouette_weight * (J_s.T * w) @ J_s / len(J_s)
                    g = g + cfg.silhouette_weight * (J_s.T * w) @ r_s / len(J_s)
                damping = 1e-3 * np.linalg.eigvalsh(Hm).max()
                if not damping > 0:  # nothing paired up: the pose is too far off for this refinement
                    return T_cam
                delta = -np.linalg.solve(Hm + damping * np.eye(6), g)
                dR = Rotation.from_rotvec(delta[:3] / scale).as_matrix()
                T_cam[:3, :3] = dR @ R
                T_cam[:3, 3] = dR @ (T_cam[:3, 3] - centre) + centre + delta[3:]
                if np.linalg.norm(delta) < 0.01 * cfg.corr_fine:  # moved (at the object's size) well under the noise
                    break
            if steps == 1:  # converged at once: a new rendering would find the same pairs
                break
        return T_cam

    def _outline_maps(self, obs: _Observation) -> tuple[np.ndarray, ...]:
        """The observed mask's signed distance (px, > 0 outside) and its gradient, and the nearest depth of
        anything else within 2 px, over the observation's box grown by ``silhouette_max_px``; the box's corner
        first. Kept with the observation: a frame's outline refinements (candidate poses) share them."""
        from scipy import ndimage

        if "outline" not in obs.cache:
            H, W = obs.mask.shape
            pad = int(np.ceil(self.config.silhouette_max_px)) + 2
            lo = np.maximum(np.asarray(obs.box[0]) - pad, 0)
            hi = np.minimum(np.asarray(obs.box[1]) + pad, [H - 1, W - 1])
            m = obs.mask[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1]
            # SciPy's exact transform, not OpenCV's DIST_MASK_PRECISE: that one gives the same mask distances
            # differing in the last bit from call to call (OpenCV 5.1, on one thread too), and tracking grew that
            # into a centimetre over a video (suite 4d seed 9's can, seed 11 in BENCHMARKS.md)
            sdf = (ndimage.distance_transform_edt(~m) - ndimage.distance_transform_edt(m)).astype(np.float32)
            d = obs.depth[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1]
            other = np.where(~m & (d > 0), d, 1e6).astype(np.float32)
            obs.cache["outline"] = (lo, sdf, *np.gradient(sdf), self.cv2.erode(other, np.ones((5, 5), np.uint8)))
        return obs.cache["outline"]

    def _outline_terms(self, X: np.ndarray, K: np.ndarray, centre: np.ndarray, lo: np.ndarray, sdf: np.ndarray,
                       grad_r: np.ndarray, grad_c: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Jacobians (M, 6), residuals (M,) metres and Huber weights (M,) of outline points X (camera frame).

        Jacobians are of the motion (turn about ``centre`` in radians times half the model's
        diagonal, shift in metres) applied in the camera frame, as in the depth term.
        The residual is the observed mask's signed distance where a point projects, minus what an
        outline pixel reads when aligned (``target``), in pixels scaled to metres at the point's depth.
        ``sdf`` and its gradients cover the pixels from ``lo`` (row, col) on.
        """
        cfg = self.config
        Z = X[:, 2]
        u = K[0, 0] * X[:, 0] / Z + K[0, 2] - lo[1]
        v = K[1, 1] * X[:, 1] / Z + K[1, 2] - lo[0]
        keep = (Z > 0) & (u >= 0) & (v >= 0) & (u < sdf.shape[1] - 1) & (v < sdf.shape[0] - 1)
        X, Z, u, v = X[keep], Z[keep], u[keep], v[keep]
        r_px = _bilinear(sdf, v, u) - target
        keep = np.abs(r_px) < cfg.silhouette_max_px
        if keep.sum() < cfg.min_observed:
            return np.zeros((0, 6)), np.zeros(0), np.zeros(0)
        X, Z, u, v, r_px = X[keep], Z[keep], u[keep], v[keep], r_px[keep]
        gr, gc = _bilinear(grad_r, v, u), _bilinear(grad_c, v, u)
        f = 0.5 * (K[0, 0] + K[1, 1])
        # d r / d X (metres per metre): the sdf gradient through the pinhole projection
        A = (Z / f)[:, None] * np.stack([gc * K[0, 0] / Z, gr * K[1, 1] / Z,
                                         -(gc * K[0, 0] * X[:, 0] + gr * K[1, 1] * X[:, 1]) / Z ** 2], axis=1)
        J = np.concatenate([np.cross(X - centre, A) / (0.5 * self.diag), A], axis=1)
        w = np.minimum(1.0, cfg.silhouette_huber_px / np.maximum(np.abs(r_px), 1e-9))
        return J, r_px * Z / f, w

    def global_registration(self, obs) -> np.ndarray | None:
        """FPFH + RANSAC of the observation against the whole model; object-to-camera (4, 4) or None.

        Open3D computes the features; the RANSAC is ours (:func:`_ransac_rigid`), seeded and
        single-threaded: Open3D's threads race for the best hypothesis, so the same frame gave
        different poses from run to run.
        """
        from scipy.spatial import cKDTree

        o3d = self.o3d
        voxel = max(self.config.fpfh_voxel_fraction * self.diag, 1e-3)
        if self._fpfh_model is None:
            model = self._model(None).voxel_down_sample(voxel)
            self._fpfh_model = (np.asarray(model.points), self._features(model, voxel))
        model_points, model_f = self._fpfh_model
        src = obs.cloud.voxel_down_sample(voxel)
        if len(src.points) < 10:
            return None
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        src.orient_normals_towards_camera_location(np.zeros(3))
        src_points, src_f = np.asarray(src.points), self._features(src, voxel)
        # each observed point's nearest model feature; a mutual-match filter leaves too few on small objects
        forward = cKDTree(model_f).query(src_f)[1]
        cam_to_obj = _ransac_rigid(src_points, model_points[forward], 1.5 * voxel,
                                   self.config.ransac_iterations, self.config.seed)
        return None if cam_to_obj is None else invert_se3(cam_to_obj)

    def _features(self, cloud, voxel: float) -> np.ndarray:
        """(N, 33) FPFH descriptors of a cloud with normals."""
        feature = self.o3d.pipelines.registration.compute_fpfh_feature(
            cloud, self.o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return np.asarray(feature.data).T


def _ransac_rigid(P: np.ndarray, Q: np.ndarray, distance: float, iterations: int, seed: int,
                  confidence: float = 0.999, batch: int = 2000) -> np.ndarray | None:
    """RANSAC over putative matches P[i] <-> Q[i] ((N, 3) each): the (4, 4) transform P -> Q with most inliers.

    Triplets are drawn with a seeded generator, in batches; a triplet whose side lengths differ by
    more than 10 % between the two clouds is skipped (Open3D's edge-length check), so are
    hypotheses that do not fit their own triplet within ``distance`` (m). Stops when ``confidence``
    says no better hypothesis is left (as Open3D), at most after ``iterations``; the winner is
    refitted to all its inliers. None when no triplet passes.
    """
    n = len(P)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best, best_count, done, needed = None, 0, 0, iterations
    while done < needed:
        k = min(batch, needed - done)
        done += k
        idx = rng.integers(0, n, (k, 3))
        p, q = P[idx], Q[idx]
        ok = np.ones(k, bool)
        for a, b in ((0, 1), (1, 2), (0, 2)):
            lp, lq = np.linalg.norm(p[:, a] - p[:, b], axis=1), np.linalg.norm(q[:, a] - q[:, b], axis=1)
            ok &= (lp > 0.9 * lq) & (lq > 0.9 * lp) & (lp > 0)
        if not ok.any():
            continue
        T = kabsch(p[ok], q[ok])
        own = np.einsum("kij,kmj->kmi", T[:, :3, :3], p[ok]) + T[:, None, :3, 3]
        T = T[(np.linalg.norm(own - q[ok], axis=2) < distance).all(axis=1)]
        if not len(T):
            continue
        moved = np.einsum("kij,nj->kni", T[:, :3, :3], P) + T[:, None, :3, 3]
        counts = (np.linalg.norm(moved - Q, axis=2) < distance).sum(axis=1)
        top = int(np.argmax(counts))
        if counts[top] > best_count:
            best, best_count = T[top], int(counts[top])
            w = best_count / n
            if w >= 1.0:
                break
            needed = min(iterations, int(np.ceil(np.log(1 - confidence) / min(np.log1p(-w ** 3), -1e-12))))
    if best is None:
        return None
    inliers = np.linalg.norm(P @ best[:3, :3].T + best[:3, 3] - Q, axis=1) < distance
    return kabsch(P[inliers], Q[inliers]) if inliers.sum() >= 3 else best
