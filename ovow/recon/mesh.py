"""Stage 4 (paper section 3.2, classical default): a watertight mesh per static/rigid object.

The paper inpaints the anchor view and lifts it with an image-to-3D model. Without those
weights we build the solid from the depth itself, on one voxel grid in the object's frame:

1. **Views.** The anchor frame (largest mask) and up to ``max_views`` frames where the object
   is seen and where its pose relative to the anchor is known (``poses_world``) or checked to
   be unchanged (no view may see through the anchor surface).
2. **Fusion and carving.** Every candidate voxel is projected into every view. Inside the
   object's mask the signed distance ``D - z`` is fused into a TSDF (mask-gated, truncated).
   Anywhere in the image a voxel lying in front of the measured surface is free space and is
   carved. Candidates are the voxels inside the anchor's (dilated) mask frustum and above the
   support plane, so what stays is the visible surface plus everything hidden behind it down
   to the support (objects rest on something). Space a nearer object hides at the anchor is a
   candidate too where another view sees it inside the object's mask (a side the camera sees
   only later). When a nearer object hides the bottom (it rises
   above the visible bottom next to it: it stands in front, not under), the hidden space straight
   below the seen surface is admitted too, down to the support. When something rests on the
   object and hides its top (its lowest edge lies on our top, along our width), the hidden space
   under it, below our top and within our width across the view, is the object's and stays
   whatever the completion says: a block under a slab holds the slab up.
   A soft object's template (``soft_template``) takes none of this: it is only as thick as its
   seen side shows, nothing lower than the lowest seen point along each slice of sight unless
   that point is near the support.
3. **Completion of the hidden side** (:mod:`ovow.recon.completion`). A single view leaves a
   "shadow" wedge behind the object and hides cavities behind its own walls. Objects resting on
   a support are, as a rule, symmetric under a half turn about a vertical axis, so the hidden
   side is the rotated seen side: ``H ∩ rot180(H)`` (``H`` = not carved). Where the observed
   surface also fits a surface of revolution about that axis, whole rings are kept or emptied,
   and a cavity seen through an opening is continued down behind the near wall; otherwise, where it
   fits one about a horizontal axis (a body of revolution lying on its side: a dumbbell), its rings
   about that axis are. The band just
   behind the observed surface is always kept, so asymmetric parts that were seen survive.
4. **Surface.** The occupancy's signed distance, replaced by the fused TSDF where the surface
   was observed, goes through marching cubes (VTK flying edges); then the largest component,
   Taubin smoothing (no shrinking), quadric decimation to ``max_vertices``, and a manifold
   check with manifold3d. Vertex colours come from the views that see each vertex.

The object frame is centred on the mesh's bounding box, with the axes of the fusion frame
(world axes for static objects, the ``poses_world`` object axes for movers).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ovow.errors import InputError, ReconstructionError, require
from ovow.recon.completion import complete, mirrored_tsdf
from ovow.recon.geometry import backproject, depth_edges, project, transform, under_seen
from ovow.recon.threads import open3d_seeded
from ovow.scene import Camera, Ground, Mesh, edges_watertight, invert_se3, make_pose

log = logging.getLogger("ovow.recon")


@dataclass(frozen=True)
class MeshConfig:
    """Defaults of the mesh stage (lengths in metres unless said otherwise)."""

    #: voxel size as a fraction of the object's largest observed extent. Walls of 4-6 mm (vases, tubes, trays,
    #: bowls) need voxels finer than the wall: against 1/40 and a 5 mm ceiling, suite 4d (GT masks) Obj-IoU
    #: 0.696 -> 0.726 on seeds 0-5 and 0.648 -> 0.675 on 6-11 (BENCHMARKS.md, session 8)
    voxel_fraction: float = 1 / 60
    voxel_min: float = 0.002  #: floor on the voxel size (thin parts of 4 cm objects survive)
    voxel_max: float = 0.003  #: ceiling on the voxel size (walls of 4 mm stay more than one voxel thick)
    #: ... and the grid holds at most this many voxels (a 40 cm object with its margins: ~25 M at 3 mm),
    #: coarsening the voxel instead: memory and time of the fusion grow with the count
    max_voxels: int = 8_000_000
    #: a soft template (``soft_template``) keeps the coarser voxel the deformable suite was measured with:
    #: at 1/60 and 3 mm the seen-thickness rule left a 2 cm board's template 3.3 cm thick (2.6 at these)
    soft_voxel_fraction: float = 1 / 40
    soft_voxel_max: float = 0.005
    max_views: int = 12  #: frames fused and carved besides the anchor (evenly spread)
    trunc_voxels: float = 3.0  #: TSDF truncation distance, in voxels
    carve_margin_voxels: float = 1.5  #: a voxel is free when at least this far in front of the measured depth
    #: space hidden by another object is ours only up to this far above our highest seen point
    occluded_headroom_voxels: float = 1.0
    mask_dilation_px: int = 2  #: the anchor mask frustum is grown by this many pixels (mask edge error)
    #: pixels of our mask this close to another instance's mask are not fused, nor counted as seen points
    #: of ours, and the space behind them is ours only up to our top: found masks stray over a contact by
    #: 1-3 px (suite 4d seed 2, no masks: 99 % of the can's pixels of the book within 3 px of the book's
    #: mask), and those pixels of a can standing on a book raised the book's top into the can
    boundary_ring_px: int = 3
    #: m: a view sees "through" the anchor surface when deeper by this. 1 cm took the view of a tube that had slid
    #: 5 mm since, and its carving cut the tube's first mesh (suite 4d seed 11, before tracking: IoU 0.23 -> 0.79)
    consistency_tol: float = 0.005
    max_see_through: float = 0.05  #: views seeing through more of the anchor surface than this fraction are not used
    symmetric_completion: bool = True  #: complete the hidden side by a half turn about a vertical axis
    #: half-turn axes within this fraction of the fewest violations compete on nearness to the centre of the
    #: seen footprint (0: ties only; 0.02 let the axis drift towards the camera while the least volume decided)
    symmetry_slack: float = 0.0
    #: the half turn keeps only what lies inside the convex hull of the seen surface, its half turn and both
    #: dropped onto the support (grown by ``hull_tol_voxels``): where a nearer object hides the space in front
    #: of a box's corner and, turned, the shadow behind it, the half turn alone kept both as fins past the
    #: box's faces (suite 4d seed 7's box, GT masks: CD-L2 0.49 -> 0.34 cm^2; seed 3's can 0.69 -> 0.40)
    symmetric_hull: bool = True
    hull_tol_voxels: float = 1.0
    #: the half-turn axis is placed (and the hull taken) with the surface the other views saw as well as the
    #: anchor's: with the anchor's part alone, a box whose end a neighbour hides at the anchor got its axis
    #: 1 cm off, and its end, seen from other frames, cut away
    axis_all_views: bool = True
    #: space hidden at the anchor (something nearer is seen there) and outside its mask frustum is the
    #: object's too where a view sees it inside the object's mask, on its surface or at most
    #: ``view_reach_fraction`` x its seen extent behind it: the side a neighbour hides at the anchor, which the
    #: moving camera sees later, was cut at the anchor's frustum (suite 4d seed 7's box, no masks: 19 mm of
    #: its seen surface off the mesh at the 90th percentile, and its tracked pose turned 22 deg to fit)
    view_admission: bool = True
    view_reach_fraction: float = 1.0
    #: the completion always keeps what lies this far behind the seen surface (seen asymmetric parts)
    band_voxels: float = 2.0
    #: complete surfaces of revolution ring by ring, and continue their seen cavities down
    revolution_completion: bool = True
    #: revolution is used when the rotated observed surface leaves H at most this often (measured:
    #: revolved shapes 0-3 %; boxes, books, trays, brackets, dumbbells 27-88 %)
    revolution_max_violation: float = 0.1
    #: ... and an object that fails it is tested again with the space other objects hide counted as not seen
    #: free (about an axis placed the same way): when it passes, its rings may reach into that space (a bowl
    #: whose side a vase in front hides, beyond the bowl's mask)
    revolution_behind_others: bool = True
    #: ... leaving out surface that leaves H at most test angles, a quarter turn among them (a mug's handle: 8-9 %
    #: of the seen surface), when it is at most this share of it: the body of a mug with its handle in view is a
    #: surface of revolution (12 % violation with the handle, 5-6 % without). A square box's corners fail at the
    #: odd multiples of 45 deg only and stay in the count; oblong boxes, boards and brackets leave out 11 % or
    #: more and still fail the test without it (12-40 %)
    revolution_max_appendage: float = 0.15
    #: an object that fails the revolution test about the vertical is tested about a horizontal axis half way up
    #: it (a dumbbell, a can on its side): lying on its widest rings, its rings about that axis are kept or
    #: emptied as a standing body's are (the space under a dumbbell's bar, hidden by a disc, is not filled)
    lying_revolution: bool = True
    #: a ring about the axis is emptied when more than this fraction of it was seen free (not one stray voxel)
    revolution_free_fraction: float = 0.1
    #: hidden space straight below the seen surface (down to the support) is the object's, also where it
    #: projects outside its mask: a foot hidden behind a nearer object is filled, not cut at the visible bottom
    hidden_foot: bool = True
    #: ... when what hides it rises this far above the visible bottom next to it: a can on a book sees the
    #: book's top in front of its base at its own bottom height (it rests there), a vase in front is higher
    foot_occluder_voxels: float = 2.0
    #: space hidden under an object that rests on ours (its lowest seen edge within this many voxels of our
    #: highest seen point, nothing of it lower) is ours, down from our top, within our width across the view:
    #: a block under a slab showed its front face only and came out a thin wedge that tipped over
    #: (suite deformable seed 4); whatever the completion says, it holds up what rests on it
    resting_tol_voxels: float = 2.0
    #: m, plus resting_edge_jump_rel x depth: what rests on the object is not looked for across a depth step
    #: larger than this (into what stands behind it)
    resting_edge_jump: float = 0.01
    resting_edge_jump_rel: float = 0.03
    #: a soft object's template (the pipeline re-meshes deformables with this on) is only as thick as its
    #: seen side shows: no space another object hides (a slab on a block grew into the block), no filled
    #: foot, and nothing lower than the lowest seen point along the same line of sight (the front face of a
    #: slab shows its thickness; filled down towards the table it came out 6.3 cm thick against 4.6)
    soft_template: bool = False
    cavity_floor: float = 0.006  #: a continued cavity stops this high above the support (a cup's hidden floor)
    #: a cavity seen through an opening is grown under the whole hidden wall (a vase's belly) when the
    #: wall at the opening is at most this thick (cups, vases, pipes 4-6 mm; a torus's hole: its 2-4 cm tube)
    vessel_max_wall: float = 0.012
    #: ... and, when the wall was not measured (no far wall's inside seen), through rings hidden by another
    #: object in at most this fraction of their voxels: a neighbour beside a pipe hides part of each ring low
    #: down, and blocking at any hidden voxel left the lower pipe walls 8-9 mm thick against 5 (suite 4d seed
    #: 3). A measured wall is grown through hidden rings: a can in front of a tube's lower half hid most of
    #: its rings, and the tube came out solid below it (suite deformable seed 9, IoU 0.48 -> 0.87)
    vessel_hidden_fraction: float = 0.5
    smooth_iterations: int = 6  #: Taubin smoothing passes (lambda 0.5, nu -0.53: no shrinkage)
    max_vertices: int = 5000  #: vertex budget after quadric decimation
    support_ring: float = 0.5  #: without a support given, search it in a ring this wide (x sqrt(mask area)) around the mask
    pad_fraction: float = 0.6  #: grid margin behind the observed points, fraction of the extent (hidden depth)
    #: ... and on the other sides (the frustum grows by perspective; 0.6 all round made the grid ~3x as big
    #: and the fine voxels of 1/60 too slow: no-mask seed 0 0.269 s/frame)
    pad_side_fraction: float = 0.15
    min_points: int = 30  #: fewest valid masked depth pixels at the anchor to attempt a mesh


def reconstruct_mesh(seq, camera: Camera, masks: np.ndarray, anchor: int, *, support: Ground | None = None,
                     poses_world: np.ndarray | None = None, others: np.ndarray | None = None,
                     config: MeshConfig = MeshConfig()) -> tuple[Mesh, np.ndarray]:
    """Watertight mesh of one instance in its object frame, and its object-to-world pose at ``anchor``.

    Parameters
    ----------
    seq : :class:`~ovow.io.sequence.Sequence` with depth (metres)
    camera : :class:`Camera` with ``len(seq)`` frames (K and world-to-camera per frame)
    masks : (T, H, W) bool, this instance's pixels per frame (all False where unseen)
    anchor : frame index of the anchor view (the largest mask)
    support : the plane the object rests on, in world; the unseen underside is filled down to it.
        None: looked for in the depth around the anchor mask (see ``_local_support``); when none is
        found, nothing is filled below what the views bound
    poses_world : (T, 4, 4) object-to-world motion when already known (rigid movers are fused in
        their own frame); None: only frames where the object did not move relative to the anchor
    others : (T, H, W) bool, the other instances' pixels per frame; our pixels next to them
        (``boundary_ring_px``) are taken as uncertain. None: every mask pixel is trusted
    config : :class:`MeshConfig`

    Returns
    -------
    mesh : :class:`Mesh`, watertight, object frame (centred on its bounding box), vertex colours
    pose : (4, 4) object-to-world at ``anchor``
    """
    masks = _check_inputs(seq, camera, masks, anchor, poses_world)
    core = _CoreMasks(masks, others, config.boundary_ring_px)
    # ref = the frame we fuse in: world for static objects, the object's own frame for movers
    E = camera.world_to_camera
    ref_to_cam = E.copy() if poses_world is None else E @ np.asarray(poses_world, np.float64)
    seq = _FrameCache(seq)  # each view is read by several steps: decode it once
    frame0 = seq[anchor]
    K0 = camera.K[anchor]
    pts_cam, _ = backproject(frame0.depth, K0, core[anchor])
    if len(pts_cam) < config.min_points:
        raise ReconstructionError(
            f"frame {anchor} has only {len(pts_cam)} valid depth pixels inside the mask (need {config.min_points}); "
            "the object is too small or its depth is missing: choose another anchor or check the depth input"
        )
    anchor_pts = transform(pts_cam, invert_se3(ref_to_cam[anchor]))
    ref_to_world = np.eye(4) if poses_world is None else np.asarray(poses_world[anchor], np.float64)
    if support is None:
        support = _local_support(frame0.depth, masks[anchor], K0, camera.camera_to_world(anchor), config)
    up, plane_d = _support_in_ref(support, ref_to_cam[anchor], ref_to_world)
    views = _select_views(seq, camera, masks, anchor, anchor_pts, ref_to_cam, config)

    eye = invert_se3(ref_to_cam[anchor])[:3, 3]  # the anchor camera's centre, fusion frame
    # a soft template keeps the grid padded on every side, as the deformable suite was measured with it
    grid = _Grid.around(anchor_pts, up, plane_d, config, eye=None if config.soft_template else eye)
    occ, field, observed, foreign, held_up, unknown = _fuse_and_carve(grid, seq, camera, masks, core, anchor, views,
                                                                      ref_to_cam, up, plane_d, anchor_pts, config)
    if config.soft_template:
        idx = np.flatnonzero(occ)
        occ[idx[_below_seen_bottom(grid.centers(idx), anchor_pts, up, plane_d, grid.voxel, eye)]] = False
    mirror = None
    if config.symmetric_completion:
        also_seen = _seen_only_in_views(seq, camera, core, views, ref_to_cam, anchor_pts, grid.voxel) \
            if config.axis_all_views and not config.soft_template else None
        occ, axis = complete(grid, occ, field, observed, foreign, anchor_pts, up, plane_d, config, eye=eye,
                             unknown=unknown, also_seen=also_seen)
        occ |= held_up
        mirror = None if axis is None else (axis, up)
    mesh_v, mesh_f = _surface(grid, occ, field, observed, config, mirror=mirror)
    colors = _vertex_colors(mesh_v, seq, camera, core, [anchor, *views], ref_to_cam, grid.voxel)
    center = 0.5 * (mesh_v.min(axis=0) + mesh_v.max(axis=0))
    mesh = Mesh(mesh_v - center, mesh_f, vertex_colors=colors)
    if not mesh.watertight:  # _surface guarantees it; this guards the invariant other stages rely on
        raise ReconstructionError("mesh stage produced a non-watertight mesh; please report this input")
    return mesh, ref_to_world @ make_pose(t=center)


def seen_surface(seq, camera: Camera, masks: np.ndarray, anchor: int, *, others: np.ndarray | None = None,
                 config: MeshConfig = MeshConfig()) -> np.ndarray:
    """(N, 3) world points of the object's surface seen at ``anchor``: the depth inside its mask, less the
    ring along other instances' masks that :func:`reconstruct_mesh` does not trust either."""
    core = _CoreMasks(np.asarray(masks, bool), others, config.boundary_ring_px)
    pts, _ = backproject(seq[anchor].depth, camera.K[anchor], core[anchor])
    return transform(pts, camera.camera_to_world(anchor))


# --------------------------------------------------------------------------- inputs and views


class _FrameCache:
    """``seq[t]`` that reads each frame once (image decoding would otherwise dominate)."""

    def __init__(self, seq):
        self._seq, self._frames = seq, {}

    def __getitem__(self, t: int):
        t = int(t)
        if t not in self._frames:
            self._frames[t] = self._seq[t]
        return self._frames[t]


class _CoreMasks:
    """``core[t]``: frame ``t``'s mask less its pixels within ``ring`` px of another instance's mask.

    A frame whose core is under half its mask (a small object seen mostly along a contact) keeps its
    whole mask: there the ring would be most of what is seen of it.
    Computed per frame on demand: the mesh stage reads a dozen frames of a hundred.
    """

    def __init__(self, masks: np.ndarray, others: np.ndarray | None, ring: int):
        self._masks, self._others, self._ring, self._cache = masks, others, int(ring), {}

    def __getitem__(self, t: int) -> np.ndarray:
        t = int(t)
        if self._others is None or self._ring <= 0:
            return self._masks[t]
        if t not in self._cache:
            cv2 = require("cv2", "mask dilation in the mesh stage", "opencv-python-headless")
            near = cv2.dilate(self._others[t].astype(np.uint8), np.ones((2 * self._ring + 1,) * 2, np.uint8)) > 0
            core = self._masks[t] & ~near
            self._cache[t] = core if 2 * core.sum() >= self._masks[t].sum() else self._masks[t]
        return self._cache[t]


def _check_inputs(seq, camera: Camera, masks, anchor: int, poses_world) -> np.ndarray:
    if not getattr(seq, "has_depth", False):
        raise InputError("the mesh stage needs depth; this input has none (an RGB-only path needs a depth backend)")
    masks = np.asarray(masks)
    T = len(seq)
    if masks.ndim != 3 or masks.shape != (T, seq.height, seq.width):
        raise InputError(f"masks must be (T, H, W) = ({T}, {seq.height}, {seq.width}), got {masks.shape}")
    if camera.n_frames != T:
        raise InputError(f"camera has {camera.n_frames} frames but the sequence has {T}")
    if not 0 <= anchor < T:
        raise InputError(f"anchor frame {anchor} is outside 0..{T - 1}")
    if poses_world is not None and np.shape(poses_world) != (T, 4, 4):
        raise InputError(f"poses_world must be (T, 4, 4) = ({T}, 4, 4), got {np.shape(poses_world)}")
    masks = masks.astype(bool)
    if not masks[anchor].any():
        raise ReconstructionError(f"the mask of the anchor frame {anchor} is empty; the anchor is the largest mask")
    return masks


def _support_in_ref(support: Ground | None, ref_to_cam_anchor: np.ndarray, ref_to_world: np.ndarray):
    """Up direction (3,) and plane offset in the fusion frame (``up . x + d = 0``; d None: no support)."""
    if support is None:
        # no support known: "up" is the anchor camera's -Y (OpenCV y points down), no floor to fill to
        cam_to_ref = invert_se3(ref_to_cam_anchor)
        return -cam_to_ref[:3, 1], None
    R, t = ref_to_world[:3, :3], ref_to_world[:3, 3]
    n_ref = R.T @ support.normal
    return n_ref, float(support.offset + support.normal @ t)


def _local_support(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                   config: MeshConfig) -> Ground | None:
    """The plane the object stands on, found in the depth just around its anchor mask (world frame).

    RANSAC (Open3D) on the pixels of a ring around the mask; accepted when the plane faces the
    camera's "up" (image -Y), the object lies above it and its lowest points touch it.
    None when no such plane is seen (then nothing is filled below the object).
    """
    cv2 = require("cv2", "support search in the mesh stage", "opencv-python-headless")
    o3d = require("open3d", "support search in the mesh stage")
    m = mask.astype(np.uint8)
    r = max(4, int(config.support_ring * np.sqrt(m.sum())))
    ring = (cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0) & ~mask
    pts, _ = backproject(depth, K, ring)
    obj, _ = backproject(depth, K, mask)
    if len(pts) < 50:
        return None
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    extent = float(np.max(np.ptp(obj, axis=0)))
    tol = max(0.002, 0.02 * extent)
    with open3d_seeded(0):
        plane, inliers = cloud.segment_plane(tol, 3, 200)
    n, d = np.asarray(plane[:3], np.float64), float(plane[3])
    if n @ [0.0, -1.0, 0.0] < 0:  # point the normal up (towards image -Y)
        n, d = -n, -d
    height = obj @ n + d
    if (len(inliers) < 0.3 * len(pts) or n @ [0.0, -1.0, 0.0] < 0.3
            or np.mean(height < -tol) > 0.05 or np.percentile(height, 2) > 0.1 * extent + tol):
        return None
    # camera frame -> world
    R, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
    n_w = R @ n
    return Ground(n_w, d - n_w @ t)


def _select_views(seq, camera, masks, anchor, anchor_pts, ref_to_cam, config: MeshConfig) -> list[int]:
    """Frames (besides the anchor) to fuse and carve: evenly spread, seen, and consistent with the anchor.

    A view is inconsistent when it sees through the anchor surface (measured depth deeper than
    the anchor points by ``consistency_tol`` for more than ``max_see_through`` of them): then
    the object moved relative to the fusion frame, and carving with it would cut it away.
    """
    seen = np.flatnonzero(masks.reshape(len(masks), -1).any(axis=1))
    seen = seen[seen != anchor]
    if len(seen) == 0 or config.max_views <= 0:
        return []
    # consider twice the budget, so rejected views leave room for others
    candidates = seen[np.unique(np.linspace(0, len(seen) - 1, min(len(seen), 2 * config.max_views)).astype(int))]
    rng = np.random.default_rng(0)
    probe = anchor_pts[rng.choice(len(anchor_pts), min(len(anchor_pts), 500), replace=False)]
    chosen = []
    for t in candidates:
        depth = seq[int(t)].depth
        pc = transform(probe, ref_to_cam[t])
        rows, cols, z = project(pc, camera.K[t])
        inside = (z > 0) & (rows >= 0) & (rows < camera.height) & (cols >= 0) & (cols < camera.width)
        d = np.zeros_like(z)
        d[inside] = depth[rows[inside], cols[inside]]
        measured = inside & (d > 0)
        if measured.sum() < 0.2 * len(probe):
            continue
        see_through = (d[measured] > z[measured] + config.consistency_tol).mean()
        if see_through <= config.max_see_through:
            chosen.append(int(t))
    if len(chosen) > config.max_views:
        chosen = [chosen[i] for i in np.linspace(0, len(chosen) - 1, config.max_views).astype(int)]
    return chosen


# --------------------------------------------------------------------------- the voxel grid


@dataclass
class _Grid:
    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0) in the fusion frame
    voxel: float
    shape: tuple[int, int, int]

    @classmethod
    def around(cls, points: np.ndarray, up: np.ndarray, plane_d: float | None, config: MeshConfig,
               eye: np.ndarray | None = None) -> _Grid:
        """A grid over the seen ``points`` (P, 3) and what may hide behind them from the camera at ``eye``
        (None: on every side), down to the support ``up . x + plane_d = 0`` when given."""
        lo, hi = points.min(axis=0), points.max(axis=0)
        extent = float(np.max(hi - lo))
        fraction, ceiling = ((config.soft_voxel_fraction, config.soft_voxel_max) if config.soft_template
                             else (config.voxel_fraction, config.voxel_max))
        voxel = float(np.clip(extent * fraction, config.voxel_min, ceiling))
        pad = config.pad_fraction * extent + 3 * voxel
        if eye is None:
            lo, hi = lo - pad, hi + pad
        else:
            # the hidden depth lies behind the seen points along the line of sight: the whole pad that way,
            # a side pad elsewhere (the anchor's mask frustum cuts what lies further sideways anyway)
            view = points.mean(axis=0) - np.asarray(eye, np.float64)
            view /= max(float(np.linalg.norm(view)), 1e-12)
            side = min(config.pad_side_fraction * extent + 3 * voxel, pad)
            lo = lo - side - (pad - side) * np.maximum(-view, 0.0)
            hi = hi + side + (pad - side) * np.maximum(view, 0.0)
        if plane_d is not None:
            # reach down to the support under the observed points, at most one extent + pad below them
            height = points @ up + plane_d
            drop = np.clip(height, 0.0, extent + pad)
            foot = points - drop[:, None] * up
            lo = np.minimum(lo, foot.min(axis=0) - 3 * voxel)
            hi = np.maximum(hi, foot.max(axis=0) + 3 * voxel)
        voxel = max(voxel, float(np.prod(hi - lo) / config.max_voxels) ** (1.0 / 3.0))
        shape = tuple(int(s) for s in np.ceil((hi - lo) / voxel).astype(int) + 1)
        return cls(lo, voxel, shape)

    def all_centers(self) -> np.ndarray:
        """(N, 3) float32 fusion-frame centres of every voxel, in flat-index order (built by broadcasting:
        unravelling every index of a fine grid took most of the fusion's time)."""
        axes = [(self.origin[a] + self.voxel * np.arange(self.shape[a])).astype(np.float32) for a in range(3)]
        out = np.empty((*self.shape, 3), np.float32)
        for a in range(3):
            out[..., a] = axes[a].reshape([-1 if b == a else 1 for b in range(3)])
        return out.reshape(-1, 3)

    def centers(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) fusion-frame centres of flat voxel indices (N,)."""
        ijk = np.stack(np.unravel_index(index, self.shape), axis=1)
        return self.origin + ijk * self.voxel

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of the voxel holding each point, and whether it is inside the grid."""
        ijk = np.rint((points - self.origin) / self.voxel).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=1)
        flat = np.zeros(len(points), np.int64)
        flat[inside] = np.ravel_multi_index(tuple(ijk[inside].T), self.shape)
        return flat, inside


def _fuse_and_carve(grid: _Grid, seq, camera, masks, core, anchor, views, ref_to_cam, up, plane_d,
                    anchor_pts: np.ndarray, config: MeshConfig):
    """Occupancy (not carved, in the anchor mask frustum, above the support), TSDF and observed flags.

    Returns flat arrays over the grid: ``occ (N,) bool``, ``tsdf (N,) float32`` (in units of the
    truncation, negative behind the surface), ``observed (N,) bool`` (TSDF has weight),
    ``foreign (N,) bool`` (in ``occ`` only because another object hides it in the anchor view),
    ``held_up (N,) bool`` (in ``occ`` under an object resting on ours: kept by the completion) and
    ``unknown (N,) bool`` (not in ``occ``, but not seen free: below our top, hidden behind another object).
    """
    cv2 = require("cv2", "mask dilation in the mesh stage", "opencv-python-headless")
    top = float(np.max(anchor_pts @ up))  # highest seen point, along up
    n = int(np.prod(grid.shape))
    cand = np.arange(n)
    pts = grid.all_centers()
    if plane_d is not None:
        keep = pts @ up + plane_d > 0.0
        cand, pts = cand[keep], pts[keep]
    # the anchor mask frustum bounds the object sideways (and keeps neighbours out of it); inside the
    # mask's convex outline, voxels hidden behind something nearer (a can standing on a book, a
    # bottle in front of a box) may be ours too: the completion and the other views decide
    mask0 = masks[anchor].astype(np.uint8)
    kernel = np.ones((2 * config.mask_dilation_px + 1,) * 2, np.uint8)
    frustum = cv2.dilate(mask0, kernel) > 0
    outline = np.zeros_like(mask0)
    cv2.fillConvexPoly(outline, cv2.convexHull(np.argwhere(mask0 > 0)[:, ::-1].astype(np.int32)), 1)
    rows, cols, z = project(transform(pts, ref_to_cam[anchor]), camera.K[anchor])
    inside = (z > 0) & (rows >= 0) & (rows < camera.height) & (cols >= 0) & (cols < camera.width)
    r, c = rows[inside], cols[inside]
    seen_pts = pts[inside]  # the voxels in the anchor view (most of the grid: index it once)
    d0 = seq[anchor].depth[r, c]
    margin = config.carve_margin_voxels * grid.voxel
    behind = (d0 > 0) & (d0 < z[inside] - margin)  # something nearer is seen at this pixel
    height = seen_pts @ up.astype(np.float32)  # along up, as ``top``
    ours = core[anchor][r, c]
    admitted = frustum[r, c] | ((outline[r, c] > 0) & behind & (not config.soft_template))
    if plane_d is not None and config.hidden_foot and not config.soft_template and _foot_hidden_in_front(
            seq[anchor].depth, mask0 > 0, camera.K[anchor], ref_to_cam[anchor], anchor_pts, up, plane_d, margin,
            config.foot_occluder_voxels * grid.voxel):
        # what rests on the support stands on its own footprint: hidden space straight below the seen
        # surface is ours too, though it projects outside the mask (a can's foot behind a vase)
        admitted[behind] |= under_seen(seen_pts[behind], anchor_pts, up, grid.voxel)
    held = np.zeros(len(r), bool)
    if not config.soft_template:
        lateral = _across_view(anchor_pts, up, invert_se3(ref_to_cam[anchor])[:3, 3])
        on_top = _resting_on_top(seq[anchor].depth, mask0 > 0, camera.K[anchor], ref_to_cam[anchor], anchor_pts,
                                 up, lateral, config.resting_tol_voxels * grid.voxel,
                                 (config.resting_edge_jump, config.resting_edge_jump_rel))
        if len(on_top):
            below_top = height <= top
            # ... straight back along the line of sight from our seen width, not the whole footprint of a
            # slab lying across us
            u_seen, u = anchor_pts @ lateral, seen_pts @ lateral.astype(np.float32)
            held = behind & below_top & (u >= u_seen.min()) & (u <= u_seen.max())
            held[held] = under_seen(seen_pts[held], on_top, up, grid.voxel)
            log.debug("something rests on the object: %d hidden voxels under it are held up", int(held.sum()))
            admitted |= held
    if config.view_admission and views and not config.soft_template:
        admitted |= _seen_in_views(seen_pts, behind & ~admitted, seq, camera, core, views, ref_to_cam, margin,
                                   config.view_reach_fraction * float(np.ptp(anchor_pts, axis=0).max()))
    # outside our own mask (hidden by another object, or in the dilation ring next to one) and along a
    # contact with another mask only up to our highest seen point: what hides the space above is resting
    # on us (a mug on a book)
    by_other = admitted & ~ours
    over = by_other & (height > top + config.occluded_headroom_voxels * grid.voxel)
    admitted &= ~over
    # not ours to fill, but not seen free either: below our top, behind something nearer that is not us
    # (inside a tube standing on a can, the can's top, which no view sees)
    unknown = np.zeros(n, bool)
    unknown[cand[inside][behind & ~admitted & ~ours & (height <= top)]] = True
    inside[inside] = admitted
    by_other, held = by_other[admitted], held[admitted]
    cand, pts = cand[inside], pts[inside]

    trunc = config.trunc_voxels * grid.voxel
    carved = np.zeros(len(cand), bool)
    tsdf_sum = np.zeros(len(cand), np.float64)
    weight = np.zeros(len(cand), np.float64)
    # voxels carved far in front of a surface are settled; later views skip them (most of the grid)
    active = np.arange(len(cand))
    for t in [anchor, *views]:
        z, d, m = _in_view(pts[active], seq, camera, core, ref_to_cam, t)
        valid = d > 0  # 0 = no reading: says nothing about free space
        sdf = d - z
        # free space: the camera saw a surface behind this voxel
        free = valid & (sdf > margin)
        carved[active[free]] = True
        fuse = valid & m & (sdf > -trunc)
        tsdf_sum[active[fuse]] += np.clip(sdf[fuse] / trunc, -1.0, 1.0)
        weight[active[fuse]] += 1.0
        active = active[~(free & (sdf > trunc))]
    occ = np.zeros(n, bool)
    occ[cand[~carved]] = True
    tsdf = np.ones(n, np.float32)
    observed = np.zeros(n, bool)
    seen = weight > 0
    tsdf[cand[seen]] = (tsdf_sum[seen] / weight[seen]).astype(np.float32)
    observed[cand[seen]] = True
    if not occ.any():
        raise ReconstructionError(
            f"every voxel of the object seen at frame {anchor} was carved as free space: its depth disagrees "
            "with the other views (a moving object needs poses_world)"
        )
    foreign = np.zeros(n, bool)
    foreign[cand[by_other & ~carved]] = True
    held_up = np.zeros(n, bool)
    held_up[cand[held & ~carved]] = True
    return occ, tsdf, observed, foreign, held_up, unknown


def _seen_in_views(points: np.ndarray, which: np.ndarray, seq, camera, core, views, ref_to_cam, margin: float,
                   reach: float) -> np.ndarray:
    """(N,) bool: ``points[which]`` that some view sees in the object's mask, on its surface or at most
    ``reach`` behind it."""
    idx = np.flatnonzero(which)
    hit = np.zeros(len(idx), bool)
    for t in views:
        z, d, m = _in_view(points[idx], seq, camera, core, ref_to_cam, t)
        hit |= m & (d > 0) & (z >= d - margin) & (z <= d + reach)
    out = np.zeros(len(which), bool)
    out[idx[hit]] = True
    return out


def _in_view(points: np.ndarray, seq, camera, core, ref_to_cam, t: int):
    """Fusion-frame ``points`` (N, 3) seen from frame ``t``: their depth ``z`` (N,), the measured depth at their
    pixel (N,) float32 (0: no reading, or outside the image) and whether the object's mask holds it (N,) bool."""
    rows, cols, z = project(transform(points, ref_to_cam[t]), camera.K[t])
    vis = (z > 0) & (rows >= 0) & (rows < camera.height) & (cols >= 0) & (cols < camera.width)
    d = np.zeros(len(points), np.float32)
    d[vis] = seq[t].depth[rows[vis], cols[vis]]
    m = np.zeros(len(points), bool)
    m[vis] = core[t][rows[vis], cols[vis]]
    return z, d, m


def _seen_only_in_views(seq, camera, core, views, ref_to_cam, anchor_pts: np.ndarray, voxel: float,
                        per_view: int = 500) -> np.ndarray:
    """(Q, 3) fusion-frame points of the object's surface that the views saw, farther than a voxel and a half
    from every point the anchor saw (up to ``per_view`` from each view)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    found = []
    for t in views:
        pts, _ = backproject(seq[t].depth, camera.K[t], core[t])
        if len(pts) > per_view:
            pts = pts[rng.choice(len(pts), per_view, replace=False)]
        found.append(transform(pts, invert_se3(ref_to_cam[t])))
    if not found:
        return np.zeros((0, 3))
    pts = np.concatenate(found)
    return pts[cKDTree(anchor_pts).query(pts, distance_upper_bound=1.5 * voxel)[0] > 1.5 * voxel]


def _foot_hidden_in_front(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, ref_to_cam: np.ndarray,
                          seen: np.ndarray, up: np.ndarray, plane_d: float, margin: float, rise: float) -> bool:
    """Whether the object's bottom is hidden by something standing in front of it, not resting under it.

    Looks at the pixels just outside the mask that are nearer than the mask next to them (the
    occluders' edge): their median height above the support must exceed the visible bottom by ``rise``.
    """
    cv2 = require("cv2", "mask dilation in the mesh stage", "opencv-python-headless")
    from scipy import ndimage

    m = mask.astype(np.uint8)
    ring = (cv2.dilate(m, np.ones((7, 7), np.uint8)) > 0) & ~mask & (depth > 0)
    # depth of the nearest mask pixel, for every pixel
    _, (ri, ci) = ndimage.distance_transform_edt(~mask, return_indices=True)
    near = ring & (depth < depth[ri, ci] - margin)
    if near.sum() < 10:
        return False
    pts, _ = backproject(depth, K, near)
    height = transform(pts, invert_se3(ref_to_cam)) @ up + plane_d
    bottom = float(np.percentile(seen @ up + plane_d, 2))
    return float(np.median(height)) > bottom + rise


def _across_view(seen: np.ndarray, up: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """Unit horizontal direction across the line of sight from ``eye`` to the ``seen`` points."""
    ahead = seen.mean(axis=0) - eye
    ahead -= (ahead @ up) * up
    return np.cross(up, ahead / max(np.linalg.norm(ahead), 1e-9))


def _resting_on_top(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, ref_to_cam: np.ndarray, seen: np.ndarray,
                    up: np.ndarray, lateral: np.ndarray, tol: float, edge: tuple[float, float]) -> np.ndarray:
    """Seen points (fusion frame) of what rests on the object: empty when nothing does.

    Candidates are the pixels near the mask (within three times its size, not across a depth edge)
    whose points lie within the object's width across the view (along ``lateral``,
    :func:`_across_view`) and no lower than its top. A connected region of them rests on the object when its lowest
    point is within ``tol`` of the object's highest seen point (none lower) and its lowest edge
    touches the object's seen surface along at least a quarter of the object's width. Something
    standing behind the object shows its lowest point higher (the line of sight over the object's
    top edge meets it further up) or, close behind, touches that line in one spot; something
    standing in front reaches lower.
    """
    cv2 = require("cv2", "connected regions in the mesh stage", "opencv-python-headless")
    from scipy.spatial import cKDTree

    u_seen, top = seen @ lateral, float(np.max(seen @ up))
    # a region must touch the object to rest on it, but may reach up well beyond the object's own size:
    # a can's lid, which tells its whole footprint, is higher above a meat can than the meat can is wide
    size = 3 * int(np.sqrt(mask.sum()))
    near = (cv2.dilate(mask.astype(np.uint8), np.ones((2 * size + 1,) * 2, np.uint8)) > 0) & ~mask & (depth > 0)
    near &= ~depth_edges(depth, *edge)  # so that it does not run on into what stands behind it
    cam_pts, pixels = backproject(depth, K, near)
    pts, (rows, cols) = transform(cam_pts, invert_se3(ref_to_cam)), pixels.T
    u, h = pts @ lateral, pts @ up
    keep = (u >= u_seen.min()) & (u <= u_seen.max()) & (h >= top - tol)
    if keep.sum() < 20:
        return np.zeros((0, 3))
    image = np.zeros(mask.shape, np.uint8)
    image[rows[keep], cols[keep]] = 1
    count, labels = cv2.connectedComponents(image, connectivity=8)
    touching = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    label_of = labels[rows[keep], cols[keep]]
    pts, h = pts[keep], h[keep]
    seen_tree, width = cKDTree(seen), float(np.ptp(u_seen))
    on_top = []
    for k in range(1, count):
        region = label_of == k
        if region.sum() < 20 or not (touching & (labels == k)).any():
            continue
        # resting: its lowest edge lies on our top, touching our seen surface, across a good share of our
        # width (what stands close behind meets the line of sight over our top edge in one spot, not along
        # it; measured on suite 4d seeds 1-5: spans 0-0.15 for neighbours, 0.28-0.92 for what rests on us)
        p_region, h_region = pts[region], h[region]
        # its lowest edge is a row of pixels, a small share of the region: the 10th lowest point
        lowest = np.partition(h_region, 9)[9]
        if not top - 0.5 * tol <= lowest <= top + tol:
            continue
        edge = p_region[h_region <= top + 2 * tol]  # a bent slab touches a block's edges, its middle a little higher
        edge = edge[seen_tree.query(edge, distance_upper_bound=2 * tol)[0] <= 2 * tol]
        if len(edge) >= 10 and np.ptp(edge @ lateral) >= 0.25 * width:
            on_top.append(p_region)
    return np.concatenate(on_top) if on_top else np.zeros((0, 3))


def _below_seen_bottom(points: np.ndarray, seen: np.ndarray, up: np.ndarray, plane_d: float | None, voxel: float,
                       eye: np.ndarray) -> np.ndarray:
    """(N,) bool: ``points`` lower than the lowest seen point in their slice of sight (``voxel`` wide) or
    the two next to it.

    A slice holds the points at one lateral position across the anchor camera's horizontal viewing
    direction; what the camera sees lowest in it (a slab's front bottom edge) is taken as the bottom of
    the hidden part behind it too. Slices with no seen point are not constrained, nor are those whose
    lowest seen point is near the support: what stands on it is filled down to it (a ball's contact
    patch is hidden below the lowest point a camera from above sees, 0.18 r up at 35 deg elevation).
    """
    from scipy import ndimage

    lateral = _across_view(seen, up, eye)
    u_seen, h_seen = seen @ lateral, seen @ up
    lo = u_seen.min() - voxel
    bins = np.floor((u_seen - lo) / voxel).astype(np.int64)
    floor = np.full(bins.max() + 2, np.inf)
    np.minimum.at(floor, bins, h_seen)
    floor = ndimage.minimum_filter1d(floor, 3)  # a neighbouring slice's lower edge is within a voxel
    free = ~np.isfinite(floor)
    if plane_d is not None:
        free |= floor + plane_d < max(2 * voxel, 0.3 * float(np.ptp(h_seen)))
    floor[free] = -np.inf
    b = np.floor((points @ lateral - lo) / voxel).astype(np.int64)
    inside = (b >= 0) & (b < len(floor))
    below = np.zeros(len(points), bool)
    below[inside] = points[inside] @ up < floor[b[inside]]
    return below


# --------------------------------------------------------------------------- surface


def _surface(grid: _Grid, occ: np.ndarray, tsdf: np.ndarray, observed: np.ndarray, config: MeshConfig,
             mirror: tuple[np.ndarray, np.ndarray] | None = None):
    """Marching cubes on the completed field -> watertight, smoothed, decimated (V, 3), (F, 3).

    ``mirror`` (axis point, up): the half-turn of the completion; a hidden voxel near the surface takes the fused
    TSDF of its image where that was seen and agrees with the occupancy (the far wall's outside is where the near
    wall's is, not where the carving margin left the hidden space).
    """
    from scipy import ndimage

    occ3 = occ.reshape(grid.shape)
    labels, count = ndimage.label(occ3)
    if count > 1:  # keep the largest connected solid
        sizes = np.bincount(labels.ravel())[1:]
        occ3 = labels == (1 + int(np.argmax(sizes)))
    # signed distance of the occupancy (voxels, negative inside), sharpened by the fused TSDF
    # where the surface was seen and agrees with the occupancy to within two voxels
    sdf = _occupancy_sdf(occ3)
    t_vox = tsdf.reshape(grid.shape) * config.trunc_voxels
    observed3, close = observed.reshape(grid.shape), np.abs(sdf) <= 2.0
    field = np.where(observed3 & close & (np.abs(t_vox - sdf) <= 2.0), t_vox, sdf)
    if mirror is not None:
        near = np.flatnonzero((~observed3 & close).ravel())
        twin, twin_seen = mirrored_tsdf(grid, tsdf, observed, near, *mirror)
        twin = twin * config.trunc_voxels
        ok = twin_seen & (np.abs(twin - sdf.ravel()[near]) <= 2.0)
        field.reshape(-1)[near[ok]] = twin[ok]  # a view: field is a fresh contiguous array
    field = np.pad(field, 1, constant_values=10.0)  # closed surface: the border is outside
    try:
        return _clean(*_marching_cubes(field, grid.origin - grid.voxel, grid.voxel), config)
    except OpenSurfaceError:
        # two solid voxels meeting at one edge or corner pinch the level set into a non-manifold
        # edge; a slightly smoothed field opens the pinch (the object's thinnest parts lose a little)
        smooth = ndimage.gaussian_filter(field, 0.7, mode="nearest")
        return _clean(*_marching_cubes(smooth, grid.origin - grid.voxel, grid.voxel), config)


def _occupancy_sdf(occ3: np.ndarray, far: float = 10.0) -> np.ndarray:
    """Signed distance (voxels, negative inside) of a non-empty occupancy (X, Y, Z) bool; ``far`` beyond
    four voxels of its bounding box.

    The distance transforms run on that grown box only: the grid's margins for hidden depth are mostly
    empty, and inside the box the result is exact (the nearest free voxel of a solid one, and the
    nearest solid voxel of a free one, lie in it).
    """
    from scipy import ndimage

    nz = np.nonzero(occ3)
    if len(nz[0]) == 0:
        raise ReconstructionError("the completed occupancy is empty: no voxel of the object is left to mesh")
    lo = np.maximum(np.array([a.min() for a in nz]) - 4, 0)
    hi = np.minimum(np.array([a.max() for a in nz]) + 5, np.array(occ3.shape))
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    sdf = np.full(occ3.shape, far)
    inner = occ3[box]
    sdf[box] = np.where(inner, 0.5 - ndimage.distance_transform_edt(inner), ndimage.distance_transform_edt(~inner) - 0.5)
    return sdf


class OpenSurfaceError(ReconstructionError):
    """Marching cubes gave a surface that is not a closed manifold."""


def _marching_cubes(field: np.ndarray, origin: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of ``field`` (X, Y, Z) sampled at ``origin + ijk * voxel``, outward faces."""
    pv = require("pyvista", "marching cubes in the mesh stage")
    image = pv.ImageData(dimensions=field.shape, spacing=(voxel,) * 3, origin=tuple(origin))
    image.point_data["f"] = field.ravel(order="F")  # VTK wants x fastest
    surf = image.contour([0.0], scalars="f", method="flying_edges").triangulate().clean()
    if surf.n_cells == 0:
        raise ReconstructionError("marching cubes found no surface: the object's occupancy is empty")
    faces = np.asarray(surf.faces).reshape(-1, 4)[:, 1:]
    return np.asarray(surf.points, np.float64), faces.astype(np.int64)


def _clean(verts: np.ndarray, faces: np.ndarray, config: MeshConfig) -> tuple[np.ndarray, np.ndarray]:
    """Largest component, outward orientation, Taubin smoothing, decimation; always watertight."""
    import trimesh

    tm = trimesh.Trimesh(verts, faces, process=True)
    parts = tm.split(only_watertight=False)
    if len(parts) > 1:
        tm = max(parts, key=lambda p: len(p.faces))
    if tm.volume < 0:
        tm.invert()
    if not edges_watertight(np.asarray(tm.faces)):
        raise OpenSurfaceError("marching cubes gave an open surface; please report this input")
    trimesh.smoothing.filter_taubin(tm, lamb=0.5, nu=-0.53, iterations=config.smooth_iterations)
    if len(tm.vertices) > config.max_vertices:
        tm = _decimate(tm, config.max_vertices)
    return np.asarray(tm.vertices), np.asarray(tm.faces, np.int64)


def _decimate(tm, max_vertices: int):
    """Quadric decimation to the vertex budget, accepted only when it stays a closed manifold."""
    o3d = require("open3d", "mesh decimation")
    manifold3d = require("manifold3d", "manifold check")
    import trimesh

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(tm.vertices), o3d.utility.Vector3iVector(tm.faces))
    target = 2 * max_vertices - 4  # closed genus-0 surface: F = 2V - 4
    for tries in range(3):
        small = mesh.simplify_quadric_decimation(target_number_of_triangles=target)
        small.remove_degenerate_triangles()
        small.remove_unreferenced_vertices()
        v, f = np.asarray(small.vertices), np.asarray(small.triangles, np.int64)
        if len(f) and edges_watertight(f):
            check = manifold3d.Manifold(manifold3d.Mesh(v.astype(np.float32), f.astype(np.uint32)))
            if check.status() == manifold3d.Error.NoError:
                return trimesh.Trimesh(v, f, process=False)
        target = int(target * 1.4)
        log.debug("decimation to %d faces broke the manifold (try %d); retrying with more", target, tries)
    log.info("decimation kept breaking the manifold; keeping %d vertices", len(tm.vertices))
    return tm


# --------------------------------------------------------------------------- appearance


def _vertex_colors(verts: np.ndarray, seq, camera, masks, views: list[int], ref_to_cam, voxel: float) -> np.ndarray:
    """(V, 4) uint8: mean colour over the views that see each vertex; unseen vertices copy the nearest seen one."""
    from scipy.spatial import cKDTree

    total = np.zeros((len(verts), 3))
    count = np.zeros(len(verts))
    for t in views:
        frame = seq[t]
        rows, cols, z = project(transform(verts, ref_to_cam[t]), camera.K[t])
        vis = (z > 0) & (rows >= 0) & (rows < camera.height) & (cols >= 0) & (cols < camera.width)
        idx = np.flatnonzero(vis)
        d = frame.depth[rows[idx], cols[idx]]
        ok = masks[t][rows[idx], cols[idx]] & (np.abs(d - z[idx]) < 2 * voxel)
        idx = idx[ok]
        total[idx] += frame.color[rows[idx], cols[idx]]
        count[idx] += 1
    seen = count > 0
    rgb = np.zeros((len(verts), 3))
    if seen.any():
        rgb[seen] = total[seen] / count[seen, None]
        if not seen.all():
            _, nearest = cKDTree(verts[seen]).query(verts[~seen])
            rgb[~seen] = rgb[seen][nearest]
    else:
        rgb[:] = seq[views[0]].color[masks[views[0]]].mean(axis=0)
    return np.concatenate([np.clip(np.rint(rgb), 0, 255), np.full((len(verts), 1), 255)], axis=1).astype(np.uint8)
