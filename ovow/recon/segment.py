"""Scene decomposition (paper stage 1, section 3.1): every object, a unique label, a mask per frame.

Given instance masks (``masks/`` or ``--masks``) are used as they are. Otherwise the CPU
default replaces the paper's Qwen3-VL + SAM3 with geometry:

1. **Support plane** by RANSAC (Open3D ``segment_plane``) on the fused points of
   ``n_key`` keyframes, world frame. Up to ``max_planes`` large planes are found; the
   nearest one to the camera is the support (the table, not the floor behind it). Its
   extent is the convex hull of its largest inlier regions.
2. **Object points**: above the support (``tau_plane`` < height < ``max_height``), inside
   its extent, not on any plane and not under one (table legs, the floor under a table).
   So a chair behind the table, the floor and the walls are background.
3. **Components** per frame on the organised point grid (:mod:`ovow.recon.components`):
   pixels separated by a depth jump or a concave crease (two objects touching, one
   stacked on another) do not connect, nor do pixels within ``core_height`` of the
   support (the blurred feet of objects standing close); a component's colour regions
   of distinct colours meeting at a concave seam are split apart (touching objects at the
   same depth), and so are two colours one above the other at a level seam (an object standing
   flush on another); parts of one object seen apart are joined again (a tray's rim, two pieces of
   one colour cut apart by an object in front of them); a level piece too thin to rise above
   ``tau_plane``, of a colour rare on the table or standing clear of the table's depth noise
   with a step at its border, is a flat object (or the flat leg of the object it touches, of its colour); what does not stand
   on the table (in 3D and in the image) is dropped.
4. **Tracking**: components are matched to the instances of the previous frames by 3D
   overlap after a constant-velocity prediction, with the Hungarian method
   (``scipy.optimize.linear_sum_assignment``), then by centroid distance; a component that
   covers two instances of two colours seen just before is split between them; a second piece
   of an occluded instance joins it; tracks broken by a short gap are joined, and so are
   tracks that are pieces of one object (seen apart in some frames only, keeping their
   distance as they move). Then, walking back from the last frame, what a track held of a
   neighbour before the two were told apart goes back to the neighbour (:func:`hand_back`).
5. Instances whose largest mask is under ``tau_area`` pixels, or seen in too few frames,
   are dropped; labels come from the labeller (``red_box_0``).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ovow.errors import require
from ovow.progress import progress
from ovow.recon.camera import auto_stride, scaled_intrinsics
from ovow.recon.components import colour_of, frame_components, grid_points, lab_colour, to_world
from ovow.recon.geometry import backproject
from ovow.recon.threads import open3d_seeded
from ovow.scene import Camera, Ground

#: points per frame a track keeps for fragment merging
FRAGMENT_SAMPLES = 150
#: px: the anchor choice measures each mask's extent on every ANCHOR_STRIDE-th pixel
ANCHOR_STRIDE = 4


@dataclass(frozen=True)
class SegmentConfig:
    """Defaults of scene decomposition (all overridable)."""

    tau_area: int = 200  #: paper tau_area: px; instances whose largest mask is smaller are dropped
    n_key: int = 3  #: paper N_key: keyframes (uniform over the video) used to find the support plane
    stride: int = 0  #: pixel subsampling for segmentation; 0 = automatic (about 200 px on the short side)
    max_planes: int = 3  #: planes looked for (support, floor, wall)
    min_plane_share: float = 0.08  #: a plane must hold this share of the keyframe points
    plane_voxel: float = 0.01  #: m, voxel size of the cloud given to RANSAC
    plane_ransac_threshold: float = 0.01  #: m, RANSAC inlier distance
    plane_iterations: int = 500  #: RANSAC iterations per plane
    tau_plane: float = 0.008  #: m, plus tau_plane_rel * depth: points this close to a plane are the plane
    tau_plane_rel: float = 0.005
    max_height: float = 0.6  #: m above the support; higher points are background
    hull_margin: float = 0.01  #: m added around the support's extent
    jump: float = 0.01  #: m, plus jump_rel * depth: neighbours farther apart in depth do not connect
    jump_rel: float = 0.03
    core_height: float = 0.02  #: m above the support: lower pixels (an object's foot) do not connect two objects
    crease_deg: float = 35.0  #: concave bend (deg) between normals that separates touching objects
    solidity_drop: float = 0.05  #: a same-coloured part joins a larger one if their union is nearly as convex (image)
    floor_share: float = 0.6  #: low pixels inside an object's image hull whose border is this much the object are its floor
    floor_rare: float = 0.5  #: ... if at least this share of them has a colour rare on the table (not a torus's hole)
    enclosed_share: float = 0.6  #: a part whose image border is this much other parts is inside them
    nest_tol: float = 0.01  #: m: a part within this of another's top and above its bottom is inside it
    rim_rise: float = 0.025  #: m: a same-coloured part within a larger one's outline rising this little above it is its rim
    amodal_gap: float = 0.15  #: m: two same-coloured pieces whose facing ends are this close, with an object in front
    #: of the gap between them, are one object behind it (0 = never joined)
    amodal_depth: float = 0.05  #: m: ... if the ends are at a consistent depth (this close in depth)
    amodal_cover: float = 0.9  #: ... and this share of the image line between the ends is nearer objects
    #: m: two pieces of one colour (within colour_edge_delta) that touch in the image along no more than this
    #: (both much wider than their contact) are one object seen past itself: a dumbbell's bar running into the
    #: weight in front of it, its end ~5 cm behind the weight's rim (suite 4d seed 10). 0 = never joined
    neck_width: float = 0.015
    touch_height: float = 0.03  #: m: a component reaching this close to the support rests on it
    touch_fraction: float = 0.6  #: ... or whose lowest point is below this fraction of its top height
    min_support_contact: int = 4  #: px (working resolution) of visible support a resting object must border
    touch_max: float = 0.06  #: m, but never higher than this (a chair seat behind the table is not resting)
    flat_min_height: float = 0.002  #: m: a flat object (a 5 mm plate) within tau_plane of the support rises at least this
    flat_rare_share: float = 0.1  #: ... and a colour this rare on the visible support, relative to its main colour
    flat_max_spread: float = 0.002  #: m: ... and is level: its 10-90 % heights differ less (a foot slopes up)
    flat_noise_sigmas: float = 8.0  #: ... or, whatever its colour, rises this many times the support's depth noise
    #: (robust std of its heights in the frame) above it, with a step at its border: a white bracket's leg on a light
    #: table under clean depth (a noisy sensor leaves this to colour)
    flat_step_share: float = 0.5  #: ... a step: the support just around it lies lower than this share of its height
    flat_colour_bin: float = 20.0  #: CIELAB (weighted as colours are compared) bin size of the support's colour histogram
    crease_min_length: int = 8  #: px (working resolution): shorter crease fragments are noise
    normal_window: int = 2  #: px (working resolution): half-width of the normal estimation window
    colour_split_delta: float = 40.0  #: CIELAB distance between two colour groups that may split a component
    colour_groups: int = 4  #: k of the k-means colour groups a component is split into before joining
    colour_min_region: int = 30  #: px (working resolution): smaller colour regions join their surroundings
    colour_edge_delta: float = 20.0  #: CIELAB distance that splits two colour regions meeting at a depth edge
    colour_crease_deg: float = 10.0  #: a colour seam splits only where the surface bends concavely this much
    stack_seam_spread: float = 0.012  #: m: two colours colour_edge_delta apart meeting at a level seam (10-90 % heights
    #: within this), one above it and the other below, are an object standing flush on another
    stack_rise: float = 0.02  #: m: ... if the upper one rises this much above the seam (a box's top face does not)
    stack_outliers: float = 0.1  #: ... all but this share of each region's pixels on its side of the seam
    stack_contact: float = 0.6  #: ... the upper one bordering the lower along this share of its outline below the seam
    stack_band: int = 3  #: px (working resolution): within this of such a seam, its height parts the two, not colour
    match_radius: float = 0.015  #: m, a point overlaps a track when this close to its predicted points
    min_overlap: float = 0.25  #: overlap below which a component does not continue a track
    piece_cover: float = 0.5  #: a matched component lying on a track (share >= this) but covering less of its predicted
    #: points than this share is a piece of it: the track keeps its velocity and its points
    match_distance: float = 0.05  #: m, centroid distance that still continues a track without overlap
    max_gap: int = 10  #: frames an instance may go unseen and still be continued
    handover: int = 2  #: frames a broken track and its continuation may overlap (seen in pieces meanwhile)
    min_frames_share: float = 0.05  #: instances seen in fewer frames (share of the video) are dropped
    max_track_points: int = 800  #: points kept per track for matching
    fragment_gap: float = 0.015  #: m: a track whose first points are this close to a group's last ones continues it
    fragment_join_gap: float = 0.04  #: m: two tracks this close wherever both are seen may be pieces of one object (cut
    #: apart by a crease or jump line a few working pixels wide)
    fragment_covisible: float = 0.7  #: ... if seen together in at most this share of the frames either is seen
    fragment_steady: float = 0.02  #: m: ... and their centroids keep their distance within this (they move as one)
    #: ... and, where one is seen without the other, it covers this share of where the other was (within
    #: 2 fragment_gap): the whole object seen as one. A can before a bottle, its track broken off while a
    #: passing tube took it, was joined to the bottle (suite 4d seed 9)
    fragment_cover: float = 0.5
    #: m: pieces farther apart than fragment_join_gap, up to this, are one object when they keep their distance
    #: within fragment_rigid_steady and one of them, seen alone next to a frame where both are, covers where the
    #: other was: the whole object was seen as one component. A dumbbell's two weights, its bar unseen in
    #: frames 0-28, 15 cm apart, 1 mm of spread, seen whole from frame 29 on (suite 4d seed 9)
    fragment_bridge_gap: float = 0.2
    fragment_rigid_steady: float = 0.005
    #: the anchor (largest mask) is not a frame where the mask took in a neighbour: one whose points span
    #: more than this much over the track's median (world extent) while it holds pixels another track held
    #: in the frames around (took_in_share) ...
    anchor_extent_tol: float = 0.25
    #: ... or more than this much over the median whatever it holds: an object hidden in most frames spans
    #: 1.5 times its median where it is seen whole (suite 4d seed 7's bracket), a merge 1.4-3.3 times (seed 9)
    anchor_extent_tol_alone: float = 1.0
    #: share of a mask's pixels that another track held, at the same depth, in its took_in_frames frames seen
    #: nearest: above it the mask took in that neighbour (an occluder moving off reveals pixels farther back)
    took_in_share: float = 0.1
    took_in_frames: int = 3
    #: m: a track's pixel farther than this from the track's points of the next frame, and within
    #: hand_back_reach of a neighbour's there (at most half as far), was the neighbour's (:func:`hand_back`)
    hand_back_near: float = 0.005
    hand_back_reach: float = 0.015
    seed: int = 0  #: RANSAC and subsampling


@dataclass(frozen=True)
class Track:
    """One instance found by the decomposition.

    label : unique ``<noun>_<index>``
    masks : (T, H, W) bool, the instance's pixels per frame (all False where not seen)
    description : free text (colour, shape, size)
    """

    label: str
    masks: np.ndarray
    description: str = ""
    #: the anchor frame when the segmenter chose it (see :func:`steady_anchor`); None: the largest mask
    anchor_frame: int | None = None

    @property
    def areas(self) -> np.ndarray:
        """(T,) mask area in pixels per frame."""
        return self.masks.reshape(len(self.masks), -1).sum(axis=1)

    @property
    def anchor(self) -> int:
        """Paper t*_i: the frame with the largest mask (of those of a steady size, when found masks)."""
        return int(np.argmax(self.areas)) if self.anchor_frame is None else int(self.anchor_frame)


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x + offset = 0`` in world, normal towards the camera, with its extent.

    The extent (a convex hull in the plane's (u, v) coordinates, grown by a margin) is kept
    as a raster of ``cell``-sized cells: testing a pixel is then one lookup, not one
    half-plane test per hull edge.
    """

    normal: np.ndarray  #: (3,)
    offset: float
    basis: np.ndarray  #: (2, 3) in-plane axes
    origin: np.ndarray  #: (2,) (u, v) of the raster's first cell
    cell: float  #: m, raster cell size
    extent: np.ndarray  #: (nu, nv) bool, True inside the (grown) hull
    inliers: int

    def distance(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset

    def inside(self, points: np.ndarray) -> np.ndarray:
        ij = np.floor((points @ self.basis.T - self.origin) / self.cell).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij[:, 0] < self.extent.shape[0]) & (ij[:, 1] < self.extent.shape[1])
        out = np.zeros(len(points), bool)
        out[ok] = self.extent[ij[ok, 0], ij[ok, 1]]
        return out

    def ground(self) -> Ground:
        return Ground(self.normal, self.offset)


@dataclass(frozen=True)
class Decomposition:
    """Output of :func:`decompose`: the instances plus the planes found on the way."""

    tracks: list[Track]
    planes: list[Plane] = field(default_factory=list)
    support: Plane | None = None  #: the plane the objects rest on (None when no plane was found)
    dropped: list[str] = field(default_factory=list)  #: why candidate instances were dropped
    given_masks: bool = False


# --------------------------------------------------------------------------- planes


def _fit_planes(points: np.ndarray, centre: np.ndarray, cfg: SegmentConfig) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Iterative RANSAC on (N, 3) world points; returns (normal, offset, inlier mask) per plane."""
    o3d = require("open3d", "support plane detection")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    down = np.asarray(pcd.voxel_down_sample(cfg.plane_voxel).points)
    with open3d_seeded(cfg.seed):
        planes = []
        remaining = down
        for _ in range(cfg.max_planes):
            if len(remaining) < max(50, cfg.min_plane_share * len(down)):
                break
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
            model, idx = cloud.segment_plane(cfg.plane_ransac_threshold, 3, cfg.plane_iterations)
            if len(idx) < cfg.min_plane_share * len(down):
                break
            n = np.asarray(model[:3], np.float64)
            d = float(model[3]) / np.linalg.norm(n)
            n /= np.linalg.norm(n)
            if n @ centre + d < 0:  # orient towards the camera: the side objects are seen from
                n, d = -n, -d
            keep = np.ones(len(remaining), bool)
            keep[idx] = False
            remaining = remaining[keep]
            planes.append((n, d))
    return planes


def _plane_extent(n: np.ndarray, d: float, masks_pts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: SegmentConfig,
                  cv2) -> Plane | None:
    """The plane with the convex hull of its largest connected inlier regions in the keyframes."""
    from scipy.spatial import ConvexHull, QhullError

    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(n, e1)])
    chosen = []
    for world, valid, depth in masks_pts:
        dist = world @ n + d
        tol = cfg.tau_plane + cfg.tau_plane_rel * depth
        inl = (valid & (np.abs(dist) < np.maximum(tol, cfg.plane_ransac_threshold))).astype(np.uint8)
        inl = cv2.morphologyEx(inl, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        count, labels, stats, _ = cv2.connectedComponentsWithStats(inl, connectivity=4)
        if count <= 1:
            continue
        areas = stats[1:, cv2.CC_STAT_AREA]
        big = 1 + np.flatnonzero(areas >= 0.5 * areas.max())
        sel = np.isin(labels, big) & valid
        chosen.append(world[sel])
    if not chosen:
        return None
    uv = np.concatenate(chosen) @ basis.T
    if len(uv) < 3:
        return None
    try:
        hull = uv[ConvexHull(uv).vertices]
    except (QhullError, ValueError):
        return None
    cell = cfg.plane_voxel / 2
    pad = cfg.hull_margin + cell
    origin = hull.min(axis=0) - pad
    shape = np.ceil((hull.max(axis=0) + pad - origin) / cell).astype(int) + 1
    extent = np.zeros((shape[1], shape[0]), np.uint8)  # rows = v, cols = u for OpenCV
    cv2.fillConvexPoly(extent, np.round((hull - origin) / cell).astype(np.int32), 1)
    grow = int(np.ceil(cfg.hull_margin / cell))
    extent = cv2.dilate(extent, np.ones((2 * grow + 1,) * 2, np.uint8)).T.astype(bool)
    return Plane(n, d, basis, origin, cell, extent, len(uv))


def find_planes(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], camera: Camera, keys: list[int],
                cfg: SegmentConfig) -> tuple[list[Plane], Plane | None]:
    """Planes of the keyframes and the support (the nearest large plane to the camera of frame 0).

    frames : per keyframe, (h, w, 3) world points, (h, w) bool valid (object pixels of given masks
        excluded) and (h, w) depth in metres
    """
    cv2 = require("cv2", "support plane detection", "opencv-python-headless")
    pts = np.concatenate([w[v] for w, v, _ in frames])
    if len(pts) < 100:
        return [], None
    centre = camera.centers[keys[0]]
    planes = []
    for n, d in _fit_planes(pts, centre, cfg):
        plane = _plane_extent(n, d, frames, cfg, cv2)
        if plane is not None:
            planes.append(plane)
    if not planes:
        return [], None
    # the support is the nearest plane: a table is closer to the camera than the floor it stands on
    support = min(planes, key=lambda p: abs(p.distance(centre[None])[0]))
    return planes, support


# --------------------------------------------------------------------------- tracking


class _Tracker:
    """3D-overlap + Hungarian association of per-frame components to instances.

    Per frame: (1) Hungarian on 3D overlap with each instance's points moved by its constant
    velocity; (2) the components and instances left over, by centroid distance (an object
    whose visible part changed shape); (3) a component still left that lies mostly on an
    instance's predicted points is a second visible piece of it (an occluder cuts it in
    two); (4) anything else starts an instance.
    """

    def __init__(self, cfg: SegmentConfig):
        self.cfg = cfg
        self.points: list[np.ndarray] = []  # last seen world points per track
        self.velocity: list[np.ndarray] = []
        self.last: list[int] = []
        self.frames: list[dict[int, np.ndarray]] = []  # t -> (h, w) bool mask
        self.centroids: list[dict[int, np.ndarray]] = []  # t -> (3,) world centroid
        self.samples: list[dict[int, np.ndarray]] = []  # t -> (<= FRAGMENT_SAMPLES, 3) world points
        self.colours: list[list[np.ndarray]] = []  # per frame seen: (3,) median CIELAB of the component
        self.rng = np.random.default_rng(cfg.seed)

    def _sub(self, pts: np.ndarray) -> np.ndarray:
        if len(pts) > self.cfg.max_track_points:
            pts = pts[self.rng.choice(len(pts), self.cfg.max_track_points, replace=False)]
        return pts

    def _record(self, j: int, t: int, mask: np.ndarray, points: np.ndarray, lab: np.ndarray) -> None:
        """Remember what fragment merging needs of track ``j``'s component at frame ``t``."""
        pts = points[:: max(1, len(points) // FRAGMENT_SAMPLES)]
        self.samples[j][t] = np.concatenate([self.samples[j][t], pts]) if t in self.samples[j] else pts
        self.colours[j].append(np.median(lab[mask], axis=0))

    def update(self, t: int, labels: np.ndarray, world: np.ndarray, lab: np.ndarray) -> None:
        """Continue the tracks with frame ``t``'s components (``labels`` (h, w) ids, ``world`` (h, w, 3) m,
        ``lab`` (h, w, 3) CIELAB colour)."""
        from scipy.optimize import linear_sum_assignment

        cfg = self.cfg
        live = [j for j in range(len(self.points)) if t - self.last[j] <= cfg.max_gap]
        ids, comps, near_c, near_t, dist = self._overlaps(t, labels, world, live)
        split = self._split_merged(t, labels, world, ids, near_t, live)
        if split is not None:
            labels = split
            ids, comps, near_c, near_t, dist = self._overlaps(t, labels, world, live)
        n_c, n_t = len(comps), len(self.points)
        overlap = np.maximum(near_c, near_t)
        matched: dict[int, int] = {}
        if n_c and live:
            rows, cols = linear_sum_assignment(1.0 - overlap[:, live])
            matched = {i: live[j] for i, j in zip(rows, cols) if overlap[i, live[j]] >= cfg.min_overlap}
        free_c = [i for i in range(n_c) if i not in matched]
        free_t = [j for j in live if j not in matched.values()]
        if free_c and free_t:
            sub = dist[np.ix_(free_c, free_t)]
            rows, cols = linear_sum_assignment(np.where(np.isfinite(sub), sub, 1e6))
            for i, j in zip(rows, cols):
                if sub[i, j] < cfg.match_distance:
                    matched[free_c[i]] = free_t[j]
        for i, (lab_id, cp) in enumerate(zip(ids, comps)):
            mask = labels == lab_id
            if i in matched:
                j = matched[i]
                dt = max(t - self.last[j], 1)
                if near_t[i, j] < cfg.piece_cover <= near_c[i, j]:
                    # only a piece of the instance is seen (a tray's rim without its floor): its centroid
                    # moved with what is hidden, not with the object, so the velocity stays, and the
                    # instance keeps its predicted points beside the piece (the whole tray seen again
                    # next frame would otherwise not overlap the piece enough and start a new instance)
                    self.points[j] = self._sub(np.concatenate([self._predicted(j, t), cp]))
                else:
                    self.velocity[j] = (cp.mean(0) - self.points[j].mean(0)) / dt
                    self.points[j] = cp
                self.last[j] = t
                self.frames[j][t] = mask
                self.centroids[j][t] = cp.mean(0)
                self._record(j, t, mask, cp, lab)
        for i, (lab_id, cp) in enumerate(zip(ids, comps)):
            if i in matched:
                continue
            mask = labels == lab_id
            host = int(np.argmax(near_c[i])) if n_t else -1
            if host >= 0 and near_c[i, host] >= cfg.min_overlap:
                # a second visible piece of an instance: add it to that instance's mask
                self.frames[host][t] = self.frames[host].get(t, np.zeros_like(mask)) | mask
                self.points[host] = self._sub(np.concatenate([self.points[host], cp])) if self.last[host] == t else cp
                self.last[host] = t
                self._record(host, t, mask, cp, lab)
                continue
            self.points.append(cp)
            self.velocity.append(np.zeros(3))
            self.last.append(t)
            self.frames.append({t: mask})
            self.centroids.append({t: cp.mean(0)})
            self.samples.append({})
            self.colours.append([])
            self._record(len(self.frames) - 1, t, mask, cp, lab)

    def _overlaps(self, t: int, labels: np.ndarray, world: np.ndarray, live: list[int]):
        """Frame ``t``'s component ids and points, and per (component, live track): the share of the
        component on the track's predicted points, the share of those the component covers, and the
        distance between their centroids."""
        from scipy.spatial import cKDTree

        ids = [i for i in np.unique(labels) if i]
        comps = [self._sub(world[labels == i]) for i in ids]
        n_c, n_t = len(comps), len(self.points)
        near_c = np.zeros((n_c, n_t))
        near_t = np.zeros((n_c, n_t))
        dist = np.full((n_c, n_t), np.inf)
        r = self.cfg.match_radius
        for j in live:
            pred = self._predicted(j, t)
            tree = cKDTree(pred)
            for i, cp in enumerate(comps):
                dist[i, j] = np.linalg.norm(cp.mean(0) - pred.mean(0))
                if dist[i, j] > 0.5:
                    continue  # far apart: skip the KD-tree queries
                near_c[i, j] = _covered(cp, tree, r)
                near_t[i, j] = _covered(pred, cKDTree(cp), r)
        return ids, comps, near_c, near_t, dist

    def _predicted(self, j: int, t: int) -> np.ndarray:
        """Track ``j``'s points moved by its constant velocity to frame ``t``."""
        return self.points[j] + self.velocity[j] * (t - self.last[j])

    def _split_merged(self, t: int, labels: np.ndarray, world: np.ndarray, ids: list[int], near_t: np.ndarray,
                      live: list[int]) -> np.ndarray | None:
        """``labels`` with each component that covers two or more tracks seen just before split between them.

        Two touching objects of different colours seen apart so far and as one component in
        this frame (their seam not found in it) are still two: each pixel goes to the track
        whose predicted points are nearest. Tracks of one colour are not split apart (the
        pieces of one object, seen apart in some frames, are joined again later). None: no
        component was split.
        """
        from scipy.spatial import cKDTree

        cfg = self.cfg
        recent = [j for j in live if t - self.last[j] <= cfg.handover]
        out = None
        for i, lab_id in enumerate(ids):
            covered = [j for j in recent if near_t[i, j] >= cfg.piece_cover]
            if len(covered) < 2:
                continue
            colours = [self._colour([j]) for j in covered]
            if min(np.linalg.norm(a - b) for k, a in enumerate(colours) for b in colours[k + 1:]) < cfg.colour_edge_delta:
                continue
            mask = labels == lab_id
            nearest = np.full(int(mask.sum()), np.inf)
            owner = np.zeros(len(nearest), np.int64)
            for k, j in enumerate(covered):
                d = cKDTree(self._predicted(j, t)).query(world[mask], k=1)[0]
                owner[d < nearest] = k
                nearest = np.minimum(nearest, d)
            if out is None:
                out = labels.copy()
            top = int(out.max())
            out[mask] = np.where(owner == 0, lab_id, top + owner)
        return out

    def _colour(self, g: list[int]) -> np.ndarray:
        """(3,) comparison colour of tracks ``g`` (:func:`ovow.recon.components.colour_of`)."""
        return colour_of(np.array([c for k in g for c in self.colours[k]]))

    def _continues(self, g: list[int], j: int) -> bool:
        """Does track ``j`` continue group ``g``, which ended as (or just before) ``j`` began?

        Its centroid is close to the group's last one, or (a large object whose visible part
        changed, e.g. a moving tray seen from a moving camera) its first points touch the
        group's last points and it has the group's colour. After a gap longer than ``max_gap``
        it must have the group's colour and reappear where the group was last seen.
        """
        from scipy.spatial import cKDTree

        cfg = self.cfg
        start = min(self.frames[j])
        first, end = min(t for k in g for t in self.frames[k]), max(t for k in g for t in self.frames[k])
        hidden_long = start - end > cfg.max_gap
        if start > end:
            last = next(self.centroids[k][end] for k in g if end in self.centroids[k])
            if not hidden_long and np.linalg.norm(self.centroids[j][start] - last) < 2 * cfg.match_distance:
                return True
            ref = end
        elif end - start <= cfg.handover and first < start and max(self.frames[j]) > end:
            ref = start  # a hand-over: the group ends just after ``j`` begins; compare where both are seen
        else:
            return False
        # after a long gap the colour too must be the group's, not merely alike
        if np.linalg.norm(self._colour(g) - self._colour([j])) >= (
                cfg.colour_edge_delta if hidden_long else cfg.colour_split_delta):
            return False
        # what the group showed in the last few frames up to then: a large object seen in pieces (a moving
        # tray's rim) shows a different piece each frame
        before = [p for k in g for t, p in self.samples[k].items() if ref - cfg.handover - 1 <= t <= ref]
        if not before:
            return False  # the group is not seen in the hand-over frames
        before, first_pts, r = np.concatenate(before), self.samples[j][start], 2 * cfg.fragment_gap
        if hidden_long:
            # hidden longer than max_gap (a passing object took it meanwhile): it continues only where it was,
            # its first view and the group's last one covering each other
            return min(_covered(first_pts, cKDTree(before), r), _covered(before, cKDTree(first_pts), r)) >= cfg.fragment_cover
        return bool(cKDTree(before).query(first_pts, k=1)[0].min() < r)

    def merged(self) -> list[dict[int, np.ndarray]]:
        """Per-instance masks with broken tracks joined: one ends, another starts close by soon after."""
        order = sorted(range(len(self.frames)), key=lambda j: min(self.frames[j]))
        groups: list[list[int]] = []
        for j in order:
            for g in groups:
                if self._continues(g, j):
                    g.append(j)
                    break
            else:
                groups.append([j])
        groups = self._join_fragments(groups)
        out = []
        for g in groups:
            frames: dict[int, np.ndarray] = {}
            for k in g:
                for t, m in self.frames[k].items():
                    frames[t] = frames[t] | m if t in frames else m
            out.append(frames)
        return out

    def _join_fragments(self, groups: list[list[int]]) -> list[list[int]]:
        """Join groups that are pieces of one object: an occluder cuts it in two in some frames only.

        Two pieces of one object have its colour, touch wherever both are seen, keep their
        distance (they move as one) and are often seen as one component, so they are seen
        *apart* in only some of their frames (``fragment_covisible``). Two objects side by
        side are seen apart in every frame and stay two. Pieces further apart than a crease
        line (``fragment_join_gap``: a dumbbell's weights, its bar unseen) join only when
        they keep their distance to a few millimetres and were seen as one component.
        """
        from scipy.spatial import cKDTree

        cfg = self.cfg

        def info(g):
            samples: dict[int, list[np.ndarray]] = {}
            for k in g:
                for t, p in self.samples[k].items():
                    samples.setdefault(t, []).append(p)
            return {t: np.concatenate(p) for t, p in samples.items()}, self._colour(g)

        groups = [list(g) for g in groups]
        infos = [info(g) for g in groups]
        merged = True
        while merged:
            merged = False
            for a in range(len(groups)):
                for b in range(a + 1, len(groups)):
                    (sa, ca), (sb, cb) = infos[a], infos[b]
                    both = sorted(set(sa) & set(sb))
                    either = len(set(sa) | set(sb))
                    if not both or len(both) > cfg.fragment_covisible * either:
                        continue
                    if np.linalg.norm(ca - cb) >= cfg.colour_split_delta:
                        continue
                    gap = max(cKDTree(sa[t]).query(sb[t], k=1)[0].min() for t in both)
                    # rigid motion keeps the distance between two parts' centroids, not their offset (it turns)
                    apart = np.array([np.linalg.norm(sa[t].mean(0) - sb[t].mean(0)) for t in both])
                    far = gap > cfg.fragment_join_gap
                    if gap > cfg.fragment_bridge_gap or apart.std() > (cfg.fragment_rigid_steady if far
                                                                      else cfg.fragment_steady):
                        continue
                    whole = (self._seen_whole(sa, sb, both), self._seen_whole(sb, sa, both))
                    # far apart, they must have been seen as one (not only never seen otherwise)
                    if False in whole or (far and whole == (None, None)):
                        continue
                    groups[a] += groups.pop(b)
                    infos[a] = info(groups[a])
                    infos.pop(b)
                    merged = True
                    break
                if merged:
                    break
        return groups

    def _seen_whole(self, sa: dict[int, np.ndarray], sb: dict[int, np.ndarray], both: list[int]) -> bool | None:
        """Whether piece ``a``, where seen without piece ``b``, covers where ``b`` was (the whole object seen
        as one component, given to ``a``): pieces of one object are; a neighbour whose own track broke off
        for a while (hidden, or taken by a passing object) is not, and stays apart.

        ``sa``, ``sb``: per-frame world samples of the two; ``both``: the frames where both are seen.
        The frames of ``a`` alone nearest to one where both are seen (within ``handover`` + 1: a mover
        has not gone far) are compared with ``b``'s samples of that frame. No such frame: None, nothing
        says either way.
        """
        from scipy.spatial import cKDTree

        cfg = self.cfg
        both_arr = np.asarray(both)
        pairs = [(t, int(both_arr[np.argmin(np.abs(both_arr - t))])) for t in sorted(set(sa) - set(sb))]
        pairs = [(t, ref) for t, ref in pairs if abs(t - ref) <= cfg.handover + 1]
        if not pairs:
            return None
        r = 2 * cfg.fragment_gap
        cover = [_covered(sb[ref], cKDTree(sa[t]), r) for t, ref in pairs]
        return float(np.median(cover)) >= cfg.fragment_cover


def _covered(points: np.ndarray, tree, r: float) -> float:
    """Share of ``points`` (N, 3) within ``r`` of the points of ``tree`` (a scipy cKDTree)."""
    return float((tree.query(points, distance_upper_bound=r)[0] < r).mean())


def _upsample(mask: np.ndarray, stride: int, depth: np.ndarray, cfg: SegmentConfig) -> np.ndarray:
    """Full-resolution mask from a subsampled one, keeping only pixels whose depth agrees with it.

    Nearest-neighbour upsampling alone gives the pixels just outside an object's silhouette
    the object's label; their depth is the background's, metres behind, and would wreck the
    object's extent.
    """
    H, W = depth.shape
    up = np.repeat(np.repeat(mask, stride, axis=0), stride, axis=1)[:H, :W]
    coarse = np.repeat(np.repeat(depth[::stride, ::stride], stride, axis=0), stride, axis=1)[:H, :W]
    return up & (depth > 0) & (np.abs(depth - coarse) < cfg.jump + cfg.jump_rel * coarse)


def _name_tracks(seq, camera: Camera, masks_list: list[np.ndarray], up: np.ndarray, labeller: Callable
                 ) -> list[tuple[str, str]]:
    """``(label, description)`` per instance, unique ``<noun>_<index>`` labels."""
    K = np.asarray(seq.K, np.float64)
    counts: dict[str, int] = {}
    names = []
    for masks in masks_list:
        t = int(np.argmax(masks.reshape(len(masks), -1).sum(1)))
        frame = seq[t]
        sel = masks[t] & (frame.depth > 0)
        rows, cols = np.nonzero(sel)
        z = frame.depth[rows, cols]
        cam = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
        noun, desc = labeller(frame.color[rows, cols], to_world(cam, camera, t), up)
        index = counts.get(noun, 0)
        counts[noun] = index + 1
        names.append((f"{noun}_{index}", desc))
    return names


def _default_up(camera: Camera) -> np.ndarray:
    """Without a support plane, 'up' is the image's up direction (-Y) of the first camera, in world."""
    return camera.camera_to_world(0)[:3, :3] @ np.array([0.0, -1.0, 0.0])


_FRAME_THREADS = 2  #: threads finding each frame's components (results do not depend on it)
_FRAME_CHUNK = 8  #: frames handed to them at once (bounds the frames held in memory)


def decompose(seq, camera: Camera, config: SegmentConfig = SegmentConfig(), *, labeller: Callable | None = None
              ) -> Decomposition:
    """Find the instances of ``seq``: given masks when it has them, else the geometric pipeline.

    Parameters
    ----------
    seq : ovow.io.sequence.Sequence with depth (metres) and intrinsics
    camera : ovow.Camera of ``seq`` (world = recon world)
    labeller : ``(colors (N, 3) uint8, points (N, 3) m, up (3,)) -> (noun, description)``;
        default :func:`ovow.recon.labels.describe`
    """
    from ovow.recon.labels import describe

    labeller = labeller or describe
    cfg = config
    T, H, W = len(seq), seq.height, seq.width
    s = cfg.stride or auto_stride(W, H, 200)
    Ks = scaled_intrinsics(np.asarray(seq.K, np.float64), s)
    keys = sorted({int(round(x)) for x in np.linspace(0, T - 1, min(cfg.n_key, T))})

    def grid(t: int, exclude: np.ndarray | None = None):
        frame = seq[t]
        depth = frame.depth[::s, ::s].astype(np.float64)
        valid = depth > 0
        if exclude is not None:
            valid &= ~exclude[::s, ::s]
        cam = grid_points(depth, Ks)
        return cam, to_world(cam, camera, t), valid, frame

    if seq.has_masks:
        return _from_given_masks(seq, camera, cfg, keys, grid, labeller)
    key_frames = [(g[1], g[2], g[0][..., 2]) for g in (grid(t) for t in keys)]
    planes, support = find_planes(key_frames, camera, keys, cfg)
    if support is None:
        return Decomposition([], planes, None, ["no support plane (table, floor) was found in the keyframes"])
    tracker = _Tracker(cfg)
    min_pixels = max(4, cfg.tau_area // (4 * s * s))

    def components(t: int):
        cam, world, valid, frame = grid(t)
        color = frame.color[::s, ::s]
        return world, cam[..., 2].astype(np.float32), color, frame_components(world, cam, color, valid, planes,
                                                                             support, min_pixels, cfg)

    depths, colours = [], []  # working-resolution depth and colour per frame, for hand_back and took_in
    # a frame's components do not depend on other frames: two threads find them (NumPy, OpenCV and SciPy
    # release the GIL for part of it: 1.3 times as fast on 2 cores), the tracker takes them in frame order
    with ThreadPoolExecutor(_FRAME_THREADS) as pool:
        found = progress((r for start in range(0, T, _FRAME_CHUNK)
                          for r in pool.map(components, range(start, min(T, start + _FRAME_CHUNK)))),
                         "segmentation", total=T)
        for t, (world, z, color, labels) in enumerate(found):
            tracker.update(t, labels, world, lab_colour(color))
            depths.append(z)
            colours.append(color)
    min_frames = max(1, int(np.ceil(cfg.min_frames_share * T)))
    kept, dropped = [], []
    candidates = hand_back(tracker.merged(), depths, colours, lambda t, z: to_world(grid_points(z, Ks), camera, t),
                           min_pixels, cfg)
    shares = took_in(candidates, np.array(depths), cfg)
    for j, frames in enumerate(candidates):
        masks = np.zeros((T, H, W), bool)
        spans = np.zeros(T)
        for t, m in frames.items():
            depth = seq[t].depth
            masks[t] = _upsample(m, s, depth, cfg)
            spans[t] = mask_span(depth, camera.K[t], camera.camera_to_world(t), masks[t])
        area = int(masks.reshape(T, -1).sum(1).max())
        if area < cfg.tau_area:
            dropped.append(f"candidate {j}: largest mask {area} px < tau_area {cfg.tau_area}")
        elif len(frames) < min_frames:
            dropped.append(f"candidate {j}: seen in {len(frames)} frame(s) < {min_frames}")
        else:
            kept.append((masks, spans, shares[j]))
    names = _name_tracks(seq, camera, [m for m, _, _ in kept], support.normal, labeller)
    tracks = [Track(label, masks, desc, steady_anchor(masks.reshape(T, -1).sum(1), spans, share, cfg))
              for (label, desc), (masks, spans, share) in zip(names, kept)]
    return Decomposition(tracks, planes, support, dropped)


def hand_back(tracks: list[dict[int, np.ndarray]], depths: list[np.ndarray], colours: list[np.ndarray],
              world_of: Callable, min_pixels: int, cfg: SegmentConfig) -> list[dict[int, np.ndarray]]:
    """``tracks`` with the pixels a track held of a neighbour, before the two were told apart, given back.

    Tracking runs forwards, so a region that one component holds of two objects until they
    are told apart goes to one track: a tube's inside, touching the can behind it, is the
    can's until the tube has moved off it, then the tube's; later the can, in one component
    with the tube, is the tube's for a while (suite 4d seed 9: the can's mesh took in the
    tube's inside, and the can was found deformable). An object hardly moves in a frame, so
    walking back from the last frame, a track's pixel of frame ``t`` farther than
    ``hand_back_near`` from the track's points at ``t + 1`` and within ``hand_back_reach``
    of a neighbour's there, at most half as far, was the neighbour's: it moves to the nearest
    such neighbour, when they are at least ``min_pixels`` and their colour is nearer the
    neighbour's than the track's (at ``t + 1``). Frames where a track is not seen at ``t + 1``
    leave its pixels as they are.

    ``tracks``: per track ``{frame: (h, w) bool}`` at working resolution (changed in place and
    returned); ``depths``, ``colours`` the working-resolution frames (m, RGB uint8);
    ``world_of(t, depth)`` their (h, w, 3) world points.
    """
    from scipy.spatial import cKDTree

    T = len(depths)
    if T < 2:
        return tracks
    later, lab_later = world_of(T - 1, depths[T - 1]), lab_colour(colours[T - 1])
    for t in range(T - 2, -1, -1):
        now, lab_now = world_of(t, depths[t]), lab_colour(colours[t])
        seen = [j for j, fr in enumerate(tracks) if t + 1 in fr and fr[t + 1].any()]
        trees = {j: cKDTree(later[tracks[j][t + 1]]) for j in seen} if len(seen) > 1 else {}
        for a in trees:
            if t not in tracks[a] or not tracks[a][t].any():
                continue
            rows, cols = np.nonzero(tracks[a][t])
            pts = now[rows, cols]
            own = trees[a].query(pts)[0]
            far = np.flatnonzero(own > cfg.hand_back_near)
            if len(far) < min_pixels:
                continue
            others = [b for b in seen if b != a]
            dist = np.stack([trees[b].query(pts[far], distance_upper_bound=cfg.hand_back_reach)[0] for b in others])
            nearest = np.argmin(dist, axis=0)
            d_b = dist[nearest, np.arange(len(far))]
            for k, b in enumerate(others):
                take = far[(nearest == k) & (d_b < cfg.hand_back_reach) & (own[far] > 2 * d_b)]
                if len(take) < min_pixels:
                    continue
                mine = colour_of(lab_now[rows[take], cols[take]])
                if (np.linalg.norm(mine - colour_of(lab_later[tracks[b][t + 1]]))
                        >= np.linalg.norm(mine - colour_of(lab_later[tracks[a][t + 1]]))):
                    continue
                given = np.zeros_like(tracks[a][t])
                given[rows[take], cols[take]] = True
                tracks[a][t] = tracks[a][t] & ~given
                tracks[b][t] = tracks[b][t] | given if t in tracks[b] else given
        later, lab_later = now, lab_now
    return tracks


def mask_span(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, mask: np.ndarray) -> float:
    """m: robust (5-95 %) world extent of a mask's points; 0 when fewer than 10 have depth."""
    pts, _ = backproject(depth, K, mask, stride=ANCHOR_STRIDE)
    if len(pts) < 10:
        return 0.0
    lo, hi = np.percentile(pts @ cam_to_world[:3, :3].T, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def took_in(tracks: list[dict[int, np.ndarray]], depths: np.ndarray, cfg: SegmentConfig) -> list[np.ndarray]:
    """Per track, (T,) the share of its mask in each frame that another track held in the frames around.

    ``tracks``: per track ``{frame: (h, w) bool}`` at working resolution; ``depths`` (T, h, w) m there.
    A pixel counts where the other track held it in one of its ``took_in_frames`` frames nearest in
    time, does not hold it now, and the depth there is the same then and now (within the depth-jump
    threshold): the surface the neighbour showed is still there, inside this mask. Where an occluder
    moved off, the pixels it held now show what was behind it, farther: they do not count.
    """
    T = len(depths)
    out = [np.zeros(T) for _ in tracks]
    seen = [np.array(sorted(fr)) for fr in tracks]
    for a, fa in enumerate(tracks):
        for t, ma in fa.items():
            n = int(ma.sum())
            if n == 0:
                continue
            rows, cols = np.nonzero(ma)
            z = depths[t][rows, cols]
            held = np.zeros(n, bool)
            for b, fb in enumerate(tracks):
                if b == a or not len(seen[b]):
                    continue
                now = fb[t][rows, cols] if t in fb else np.zeros(n, bool)
                for u in seen[b][np.argsort(np.abs(seen[b] - t), kind="stable")[:cfg.took_in_frames]]:
                    same = np.abs(depths[u][rows, cols] - z) < cfg.jump + cfg.jump_rel * z
                    held |= fb[int(u)][rows, cols] & ~now & same
            out[a][t] = held.mean()
    return out


def steady_anchor(areas: np.ndarray, spans: np.ndarray, took: np.ndarray, cfg: SegmentConfig) -> int:
    """The frame of the largest mask (``areas`` (T,) px) that did not take in a neighbour.

    A found mask is largest where it took in a neighbour (a tube passing before a can): its points
    then span both objects, and the mesh built from it spans them too (suite 4d seed 9: 20-40 cm deep
    meshes of 7 cm objects). An object's own extent stays put however it moves or turns, unless it is
    hidden in most frames: then its whole is seen, and spans more than the median, in a few only. So a
    frame whose extent (``spans`` (T,) m, :func:`mask_span`; 0: not measured) exceeds the track's median
    by more than ``anchor_extent_tol`` is left out where it holds another track's pixels (``took``
    (T,), :func:`took_in`, above ``took_in_share``), and by more than ``anchor_extent_tol_alone`` in any case.
    """
    measured = np.flatnonzero((areas > 0) & (spans > 0))
    if len(measured) < 3:
        return int(np.argmax(areas))
    ratio = spans[measured] / np.median(spans[measured])
    took_some = took[measured] > cfg.took_in_share
    steady = measured[(ratio <= 1.0 + cfg.anchor_extent_tol)
                      | (~took_some & (ratio <= 1.0 + cfg.anchor_extent_tol_alone))]
    return int(steady[np.argmax(areas[steady])])


def _from_given_masks(seq, camera, cfg, keys, grid, labeller) -> Decomposition:
    """Instances from the input's instance-id masks (used as they are), plus the support plane."""
    T, H, W = len(seq), seq.height, seq.width
    ids: set[int] = set()
    for t in range(T):
        ids.update(int(i) for i in np.unique(seq[t].mask) if i != 0)
    order = sorted(ids)
    masks_list = [np.zeros((T, H, W), bool) for _ in order]
    index = {i: k for k, i in enumerate(order)}
    for t in range(T):
        m = seq[t].mask
        for i in np.unique(m):
            if i != 0:
                masks_list[index[int(i)]][t] = m == i
    kept, dropped = [], []
    for i, masks in zip(order, masks_list):
        area = int(masks.reshape(T, -1).sum(1).max())
        if area < cfg.tau_area:
            dropped.append(f"mask id {i}: largest mask {area} px < tau_area {cfg.tau_area}")
        else:
            kept.append(masks)
    # the support plane is found on the background only (given objects excluded)
    any_obj = [np.any([m[t] for m in masks_list], axis=0) if masks_list else None for t in keys]
    key_frames = [(g[1], g[2], g[0][..., 2]) for g in (grid(t, ex) for t, ex in zip(keys, any_obj))]
    planes, support = find_planes(key_frames, camera, keys, cfg)
    up = support.normal if support is not None else _default_up(camera)
    names = _name_tracks(seq, camera, kept, up, labeller)
    tracks = [Track(label, masks, desc) for (label, desc), masks in zip(names, kept)]
    return Decomposition(tracks, planes, support, dropped, given_masks=True)


def segment(seq, camera: Camera, config: SegmentConfig = SegmentConfig()) -> list[Track]:
    """The instances of ``seq`` (see :func:`decompose`, which also returns the planes)."""
    return decompose(seq, camera, config).tracks
