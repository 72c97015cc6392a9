"""Motion class of an instance (paper section 3.1): static, rigid or deformable.

The paper asks a VLM for the class; here it is measured from the registered motion, which
is what the class means physically:

- **static**: the object's surface, placed by the world-frame pose of each frame (camera
  motion already compensated, eq. 9), stays within ``tau_translation`` of where the anchor
  pose puts it on (almost) every tracked frame. Measuring the *surface* rather than the
  pose's angle matters: a ball or a can "turns" freely about its axis under ICP without
  anything visible moving;
- **deformable**: the rigid fit of the mesh does not explain the observations on a lasting
  share of frames, measured both ways (:func:`rigid_fit_residual`: observed points off the
  posed mesh, and the camera seeing past where the posed mesh should be), as a rise above
  the best-fitting frame (:func:`shape_changes`). Only the surface the anchor frame saw is
  compared (the rest of a single-view mesh is a guess that an orbiting camera or a turn
  shows wrong), and a frame the anchor pose explains is no change even where the tracked
  pose slid. A rigid object still fits somewhat worse where it turns or the view changes,
  so the thresholds are loose there, and tight on frames that show what the anchor frame
  showed (a sponge compressed, a ball squashed, a slab bent in place). Without that
  evidence the tracker's residual decides: above ``tau_rmse`` on a large share of the
  tracked frames;
- **rigid**: otherwise.

Robust statistics (a percentile, not the maximum) keep one bad registration from
turning a still object into a mover.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.scene import Motion, invert_se3, rotation_angle_deg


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
    shape_percentile: float = 90.0  #: of observed-point-to-posed-surface distances, the per-frame rigid-fit residual
    tau_shape: float = 0.006  #: m; a rigid-fit residual this far above the anchor frame's means the shape changed
    #: or this fraction of the object's size, whichever is larger: a rigid mover tracked across a turn
    #: with a single-view mesh reaches ~6 % (its unseen sides come into view), a bending slab 10-20 %
    tau_shape_rel: float = 0.08
    shape_share: float = 0.12  #: share of observed frames (at least ``shape_min_frames``) that must exceed it
    shape_min_frames: int = 3  #: a shape change lasts; fewer frames are a segmentation or tracking glitch
    shape_points: int = 2000  #: observed points per frame used for the rigid-fit residual
    free_space_margin: float = 0.01  #: m; the camera sees this far past the posed mesh: the mesh is not there
    #: rise of the share of the posed mesh's pixels seen through that means deformation (rigid movers
    #: with a single-view mesh reach ~0.15, a bending slab ~0.45, a compressed sponge only ~0.1)
    tau_free_space: float = 0.25
    #: deg; frames whose camera direction (world, from the object's centre) is within this of the anchor's,
    #: on an object not turned since the anchor, show no side the anchor did not, so a single-view mesh
    #: cannot explain a rise of the residual there
    still_view_deg: float = 8.0
    #: and whose centre is within this fraction of the object's size of the anchor's (deformables pushed in
    #: place stay within ~0.17: a squashed ball 0.17, a pushed sponge 0.15, a bent slab 0.04)
    still_shift_rel: float = 0.2
    #: rise of the free-space share on such still-view frames that means deformation: rigid objects
    #: stay within ~0.003 there (~0.06 along a thin object's outline without ``free_space_edge_px``),
    #: a compressed sponge reaches ~0.17, a squashed ball ~0.1
    tau_free_space_still: float = 0.05
    #: m, and as a fraction of the size (the larger counts): rise of the rigid-fit residual on
    #: still-view frames that means deformation, on enough of them (``shape_share``). Rigid and static
    #: objects stay within 0.66 mm there at any size (suite 4d seeds 0-11 and deformable 0-9 with the
    #: given masks, 7-43 cm), 0.72 mm for a 7 cm bar mostly hidden under a slab; squashed balls reach
    #: 2.8-5.1 mm, slabs bent at one end only 1.9-3.6 mm (the tracked pose tilts to follow the bend),
    #: so the size term is small
    tau_shape_still: float = 0.0015
    tau_shape_still_rel: float = 0.005
    #: cosine: only mesh surface whose normal faced the anchor camera by more than this was seen when the mesh
    #: was built (the rest is completion); observed points nearest to other surface, and free space behind
    #: it, are no evidence of deformation: a rigid object under an orbiting camera shows sides that the
    #: single-view mesh only guessed. -1 counts all of the surface
    facing_cos: float = 0.2
    #: m; frames whose tracked centre is within this of the anchor's are also fitted at the anchor pose and the
    #: better fit counts: a static object's tracked pose can slide 1-2 cm along a symmetric or partly seen
    #: surface under an orbiting camera (seed 5's cone: a 15 mm rise at the tracked pose, 1 mm at the anchor
    #: pose), while a deforming object fits neither. Or jump: the same cone's tracked pose, with a mesh
    #: bounded by its seen surface's hull, left it by 14 cm on some frames (the anchor pose fitted them within
    #: 1.5 mm) and it was taken for deformable at 3 cm (session 22). None tries every frame; 0 uses the
    #: tracked pose only
    anchor_fit_radius: float | None = None
    #: px; free space is counted this far inside the posed mesh's silhouette only: a pixel of pose or mask
    #: error along the outline of a thin object (a 2 cm bar) is already ~5 % of its pixels, while a
    #: compressed sponge or a bent slab frees whole regions. 0 counts the outline too
    free_space_edge_px: int = 2

    def tau_shape_for(self, extent: float, still: bool = False) -> float:
        """m: the rise of the rigid-fit residual that means deformation for an object of size ``extent`` (m)."""
        if still:
            return max(self.tau_shape_still, self.tau_shape_still_rel * extent)
        return max(self.tau_shape, self.tau_shape_rel * extent)


@dataclass(frozen=True)
class MotionEvidence:
    """What the class was decided from (recorded in scene.meta)."""

    motion: Motion
    translation: float  #: m, robust world displacement from the anchor pose
    rotation_deg: float  #: deg, robust rotation from the anchor pose
    rmse: float  #: m, median rigid-fit residual over the tracked frames
    frames_used: int
    moved: bool = False  #: the posed surface moved (whatever the class: a deformable may move too)


def measure_motion(
    poses: np.ndarray,
    rmse: np.ndarray,
    *,
    anchor: int = 0,
    fitness: np.ndarray | None = None,
    extent: float = 0.0,
    vertices: np.ndarray | None = None,
    shape_residual: np.ndarray | None = None,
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
    shape_residual : :func:`rigid_fit_residual` (distance (T,), free space (T,), view (T, 3)); the view may be
        left out (then every frame counts as a new view); when given, an object whose rigid fit
        degrades on a lasting share of frames (:func:`shape_changes`) is deformable even if its pose
        stays put (a ball squashed in place); else the tracker's rmse decides (``tau_rmse``)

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
    angle = rotation_angle_deg(rel[:, :3, :3])
    translation = float(np.percentile(shift, config.percentile))
    rotation = float(np.percentile(angle, config.percentile))
    residual = rmse[used & np.isfinite(rmse)]
    median_rmse = float(np.median(residual)) if residual.size else 0.0
    tau_t = max(config.tau_translation, config.tau_translation_rel * extent)
    if vertices is not None and len(vertices) >= 4:
        moving = _surface_shift(np.asarray(vertices, np.float64), rel, config) > tau_t
    else:
        moving = translation > tau_t or rotation > config.tau_rotation_deg
    if shape_residual is not None:
        distance, free_space, *view = (np.asarray(x, np.float64) for x in shape_residual)
        still = None
        if view and vertices is not None and len(vertices) >= 4:
            # frames that show the sides the anchor showed: seen from the anchor's direction, and not turned
            # (a turn that maps the surface onto itself, a ball or a can spun by ICP, shows nothing new)
            cos = np.clip(view[0] @ view[0][anchor], -1.0, 1.0)
            turn = invert_se3(poses[anchor]) @ poses
            turn[:, :3, 3] = 0.0
            shifts = _surface_shifts(np.asarray(vertices, np.float64), turn)
            # and not carried far: a move by a good part of its size changes the perspective and what occludes
            # it, so a rigid tray slid 20 cm under a static camera (6 deg) fits worse by 2-3 mm on its way
            near = np.linalg.norm(poses[:, :3, 3] - poses[anchor, :3, 3], axis=1) <= config.still_shift_rel * extent
            still = (np.degrees(np.arccos(cos)) <= config.still_view_deg) & (shifts <= tau_t) & near
        deforming = shape_changes(distance, free_space, anchor, extent, config, still=still)
        motion = Motion.DEFORMABLE if deforming else Motion.RIGID if moving else Motion.STATIC
    elif not moving:
        motion = Motion.STATIC
    elif residual.size and np.mean(residual > config.tau_rmse) >= config.deformable_share:
        motion = Motion.DEFORMABLE
    else:
        motion = Motion.RIGID
    return MotionEvidence(motion, translation, rotation, median_rmse, int(used.sum()), bool(moving))


def _surface_shifts(vertices: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """(N,) median distance (m) between the surface posed at each frame and at the anchor.

    rel : (N, 4, 4) anchor-to-frame motions in the object frame.
    """
    from scipy.spatial import cKDTree

    sample = vertices[np.random.default_rng(0).choice(len(vertices), min(400, len(vertices)), replace=False)]
    tree = cKDTree(vertices)
    return np.array([np.median(tree.query(sample @ R.T + t)[0]) for R, t in zip(rel[:, :3, :3], rel[:, :3, 3])])


def _surface_shift(vertices: np.ndarray, rel: np.ndarray, config: MotionConfig) -> float:
    """Robust distance (m) between the surface posed at each frame and at the anchor (see :func:`_surface_shifts`)."""
    return float(np.percentile(_surface_shifts(vertices, rel), config.percentile))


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


def rigid_fit_residual(seq, camera, masks: np.ndarray, vertices: np.ndarray, faces: np.ndarray, poses: np.ndarray,
                       config: MotionConfig = MotionConfig(), *,
                       anchor: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rigid fit's residual over time, both ways: data -> model distance and model -> data free space.

    This is the full rigid-fit residual, not the tracker's inlier rmse (which is truncated
    at its correspondence distance, so a squashed ball that ICP slides onto its visible top
    still scores well). Both directions are needed: a sponge compressed along one axis keeps
    its observed points on the template's planes (data -> model stays small) but the rigid
    template now covers pixels where the camera sees the background *behind* it.

    Only the surface the anchor frame saw counts (``facing_cos``): the mesh is built from
    that view, and what it guessed of the other sides is no evidence when they come into
    view. Frames are also fitted at the anchor pose (those within ``anchor_fit_radius`` of it;
    all by default), so a tracked pose that slid or jumped on a still object does not read as a shape change.

    Parameters
    ----------
    seq : sequence with depth (metres); camera : ovow.Camera
    masks : (T, H, W) bool; vertices (V, 3) / faces (F, 3): the object-frame mesh
    poses : (T, 4, 4) object-to-world as tracked rigidly
    anchor : the frame the mesh was built from; None = the largest mask (paper t*_i, as the track's)

    Returns
    -------
    distance : (T,) metres, ``shape_percentile`` of the distances from the observed points to the posed
        surface (zero for a point whose nearest surface the anchor did not see)
    free_space : (T,) share of the posed mesh's pixels where the camera sees past it (outside the mask
        and farther than the mesh by ``free_space_margin``) on surface the anchor saw, at least
        ``free_space_edge_px`` inside the mesh's outline; occluders in front do not count. NaN where
        the object has fewer than 10 valid pixels.
    view : (T, 3) unit direction from the object's posed centre to the camera, world frame: where it
        stays near the anchor's and the object has not turned, the camera sees the same sides
        as when the mesh was built (measured in the world, not the object frame: ICP may spin a
        ball or a can about its axis without anything visible changing)
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    T = len(poses)
    if anchor is None:
        anchor = int(np.argmax(masks.reshape(T, -1).sum(axis=1)))
    # the anchor camera's centre in the object frame: surface facing it is what the mesh was built from
    eye_anchor = (invert_se3(poses[anchor]) @ camera.camera_to_world(anchor))[:3, 3]
    distance, free = np.full(T, np.nan), np.full(T, np.nan)
    # a frame that repeats the inputs of the last fitted one exactly (a still object under a still camera, where
    # the tracker kept the pose) fits as it did; each frame samples its points with its own seed, so a residual
    # does not depend on which frames before it were fitted
    fitted = None
    for t in range(T):
        view = (seq[t].depth, masks[t], camera.K[t], camera.world_to_camera[t], poses[t])
        if fitted is not None and all(np.array_equal(a, b) for a, b in zip(view, fitted)):
            distance[t], free[t] = distance[t - 1], free[t - 1]
            continue
        fitted = view
        distance[t], free[t] = _fit(scene, view[0], masks[t], camera.K[t], camera.camera_to_world(t), poses[t],
                                    vertices, eye_anchor, config, np.random.default_rng((0, t)))
    near = np.ones(T, bool) if config.anchor_fit_radius is None else \
        np.linalg.norm(poses[:, :3, 3] - poses[anchor, :3, 3], axis=1) <= config.anchor_fit_radius
    near[anchor] = False
    # the anchor pose is tried only where the tracked one leaves a rise the tight thresholds would count (a
    # rigid object fitting well at its tracked pose does not need it: one fit per frame), and it replaces
    # the tracked pose only where it explains the frame within those thresholds: "not moved, not changed"
    # holds or not as a whole (a slab bent at one end fits the anchor pose better at the 90th percentile
    # than its tilted tracked pose, but not within them)
    d_rise, f_rise = _rise(distance, free, anchor)
    with np.errstate(invalid="ignore"):
        d_ref, f_ref = np.nanmax(distance - d_rise), np.nanmax(free - f_rise)  # the reference frames' values
    tau_still = config.tau_shape_for(float(np.linalg.norm(np.ptp(vertices, axis=0))), still=True)
    for t in np.flatnonzero(near & ((d_rise > tau_still) | (f_rise > config.tau_free_space_still))):
        d, f = _fit(scene, seq[t].depth, masks[t], camera.K[t], camera.camera_to_world(t), poses[anchor], vertices,
                    eye_anchor, config, np.random.default_rng((0, t)))
        if d - d_ref <= tau_still and not f - f_ref > config.tau_free_space_still:  # NaN: no free-space evidence
            distance[t], free[t] = d, f
    # unit direction from the posed mesh centre (the object frame's origin) to the camera centre
    eye = camera.centers - poses[:, :3, 3]
    eye /= np.maximum(np.linalg.norm(eye, axis=1, keepdims=True), 1e-12)
    return distance, free, eye


def _fit(scene, depth: np.ndarray, mask: np.ndarray, K: np.ndarray, c2w: np.ndarray, pose: np.ndarray,
         vertices: np.ndarray, eye_anchor: np.ndarray, config: MotionConfig, rng) -> tuple[float, float]:
    """One frame's (distance, free space) of :func:`rigid_fit_residual` with the mesh at ``pose``; NaN if unseen."""
    import cv2
    import open3d as o3d

    from ovow.recon.deform import observed_points

    nan = float("nan")
    if mask.sum() < 10:
        return nan, nan
    H, W = mask.shape
    c2o = invert_se3(pose) @ c2w
    pts = observed_points(depth, mask, K, c2o)
    if len(pts) < 10:
        return nan, nan
    if len(pts) > config.shape_points:
        pts = pts[rng.choice(len(pts), config.shape_points, replace=False)]
    closest = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    near = closest["points"].numpy().astype(np.float64)
    # a point nearest to surface the anchor did not see is no evidence; it still counts in the share of
    # points (as explained), so dropping it cannot make the rest weigh more (a mug's handle seen behind
    # a wrongly spun pose stays under the 90th percentile, as it is without this filter)
    off = np.linalg.norm(pts - near, axis=1)
    off[~_faces_eye(closest["primitive_normals"].numpy(), near, eye_anchor, config.facing_cos)] = 0.0
    distance = float(np.percentile(off, config.shape_percentile))
    # rays through the pixels of the posed mesh's bounding box, cast in the object frame
    o2c = invert_se3(c2o)
    cam_v = vertices @ o2c[:3, :3].T + o2c[:3, 3]
    if (cam_v[:, 2] <= 1e-3).any():
        return distance, nan
    uv = cam_v[:, :2] / cam_v[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int), 0, [W - 1, H - 1])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int), 0, [W - 1, H - 1])
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    dirs = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(uu.shape)], axis=-1).reshape(-1, 3)
    dirs = dirs @ c2o[:3, :3].T
    rays = np.concatenate([np.broadcast_to(c2o[:3, 3], dirs.shape), dirs], axis=1)
    cast = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    z_model = cast["t_hit"].numpy()  # = camera z (dir z=1)
    hit = np.isfinite(z_model)
    if hit.sum() < 10:
        return distance, nan
    # as for the points: free space counts where it is evidence (inside the outline, on surface the
    # anchor saw) and the share is of all the mesh's pixels
    if config.free_space_edge_px > 0:
        r = config.free_space_edge_px
        inner = cv2.erode(hit.reshape(vv.shape).astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8),
                          borderValue=0).ravel() > 0
    else:
        inner = hit.copy()
    inner[inner] = _faces_eye(cast["primitive_normals"].numpy()[inner], c2o[:3, 3] + dirs[inner] * z_model[inner, None],
                              eye_anchor, config.facing_cos)
    z_obs = depth[vv.ravel(), uu.ravel()]
    past = (z_obs > z_model + config.free_space_margin) & ~mask[vv.ravel(), uu.ravel()] & inner
    return distance, float(past[hit].mean())


def _faces_eye(normals: np.ndarray, points: np.ndarray, eye: np.ndarray, min_cos: float) -> np.ndarray:
    """(N,) bool: surface at ``points`` with (unit) ``normals`` faces the camera centre ``eye`` by more than ``min_cos``."""
    to_eye = eye - points
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-12)
    return np.einsum("ij,ij->i", normals, to_eye) > min_cos


def _rise(distance: np.ndarray, free_space: np.ndarray, anchor: int,
          among: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T,) rises of both statistics above their reference frame (NaN where not measured); see :func:`shape_changes`.

    among : (T,) bool, the frames the reference is taken from (when one besides the anchor is measured)
    """

    def rise(x: np.ndarray) -> np.ndarray:
        # the anchor frame fits its own mesh best; the tracked poses of the other frames may sit a
        # constant fraction of a millimetre off it, so the best of those is the reference
        seen = np.isfinite(x)
        others = seen.copy()
        others[anchor] = False
        if among is not None and (others & among).any():
            others &= among
        ref = others if others.any() else seen
        return x - np.min(x[ref]) if ref.any() else np.full(len(x), np.nan)

    return rise(np.asarray(distance, np.float64)), rise(np.asarray(free_space, np.float64))


def shape_changes(distance: np.ndarray, free_space: np.ndarray, anchor: int, extent: float,
                  config: MotionConfig = MotionConfig(), *, still: np.ndarray | None = None) -> bool:
    """True when the rigid fit (:func:`rigid_fit_residual`) degrades from the anchor's on a lasting share of frames.

    The residual of the best-fitting frame other than the anchor (which fits the mesh built
    from it best of all) is the mesh's own error; the rise above it is the evidence (on
    ``still`` frames, above the best still frame).
    A rigid object's single-view mesh also degrades when sides the anchor did not see come
    into view (it moves, or the camera orbits), which the loose thresholds allow for; on
    ``still`` frames ((T,) bool: the object not turned since the anchor and seen from the
    anchor's direction; see :func:`measure_motion`) nothing new is in view, and the tight
    ``*_still`` thresholds apply: that is what catches a sponge compressed in place, whose
    residual rises less than a turning box's.
    """
    # a frame counts where the object's points were measured; free space may be missing there (a mesh
    # too thin for an inside ``free_space_edge_px`` from its outline): no evidence either way
    seen = np.isfinite(distance)
    if not seen.any():
        return False
    tau = config.tau_shape_for(extent)
    d_rise, f_rise = (np.nan_to_num(x[seen], nan=0.0) for x in _rise(distance, free_space, anchor))
    over = (d_rise > tau) | (f_rise > config.tau_free_space)
    if still is not None:
        # measured against the best still frame: a frame that shows none of the surface the anchor saw
        # (an orbiting camera behind the object) fits "perfectly" and says nothing of the anchor's view
        still = np.asarray(still, bool)
        d_still, f_still = (np.nan_to_num(x[seen], nan=0.0) for x in _rise(distance, free_space, anchor, among=still))
        tau_still = config.tau_shape_for(extent, still=True)
        over |= still[seen] & ((d_still > tau_still) | (f_still > config.tau_free_space_still))
    return int(over.sum()) >= max(config.shape_min_frames, config.shape_share * seen.sum())
