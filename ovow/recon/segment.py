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
3. **Components** per frame on the organised point grid: pixels separated by a depth
   jump or a concave crease (two objects touching, one stacked on another) do not
   connect; a component whose colours form two distinct, coherent regions meeting at a
   non-convex seam is split in two (touching objects at the same depth).
4. **Tracking**: components are matched to the instances of the previous frames by 3D
   overlap after a constant-velocity prediction, with the Hungarian method
   (``scipy.optimize.linear_sum_assignment``); unmatched components start instances.
5. Instances whose largest mask is under ``tau_area`` pixels, or seen in too few frames,
   are dropped; labels come from the labeller (``red_box_0``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ovow.errors import require
from ovow.progress import progress
from ovow.recon.camera import auto_stride, scaled_intrinsics
from ovow.scene import Camera, Ground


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
    crease_deg: float = 35.0  #: concave bend (deg) between normals that separates touching objects
    nest_tol: float = 0.01  #: m: a part within this of another's top and above its bottom is inside it
    touch_height: float = 0.03  #: m: a component reaching this close to the support rests on it
    touch_fraction: float = 0.6  #: ... or whose lowest point is below this fraction of its top height
    crease_min_length: int = 8  #: px (working resolution): shorter crease fragments are noise
    normal_window: int = 2  #: px (working resolution): half-width of the normal estimation window
    colour_split_delta: float = 40.0  #: CIELAB distance between two colour groups that may split a component
    colour_coherence: float = 0.85  #: share of each colour group in its largest connected region
    colour_crease_deg: float = 10.0  #: a colour seam splits only where the surface bends concavely this much
    match_radius: float = 0.015  #: m, a point overlaps a track when this close to its predicted points
    min_overlap: float = 0.25  #: overlap below which a component does not continue a track
    min_frames_share: float = 0.05  #: instances seen in fewer frames (share of the video) are dropped
    max_track_points: int = 800  #: points kept per track for matching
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

    @property
    def areas(self) -> np.ndarray:
        """(T,) mask area in pixels per frame."""
        return self.masks.reshape(len(self.masks), -1).sum(axis=1)

    @property
    def anchor(self) -> int:
        """Paper t*_i: the frame with the largest mask."""
        return int(np.argmax(self.areas))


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


# --------------------------------------------------------------------------- geometry helpers


def _grid_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(h, w, 3) camera-frame points of a (subsampled) depth map with intrinsics K; z = 0 where invalid."""
    h, w = depth.shape
    u = (np.arange(w) - K[0, 2]) / K[0, 0]
    v = (np.arange(h) - K[1, 2]) / K[1, 1]
    return np.stack([u[None, :] * depth, v[:, None] * depth, depth], axis=-1)


def _to_world(points: np.ndarray, camera: Camera, t: int) -> np.ndarray:
    c2w = camera.camera_to_world(t)
    return points @ c2w[:3, :3].T + c2w[:3, 3]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis (much faster than ``(a * b).sum(-1)`` for 3-vectors)."""
    return np.einsum("...i,...i->...", a, b)


def _normals(cam_pts: np.ndarray, valid: np.ndarray, k: int, edges: np.ndarray) -> np.ndarray:
    """(h, w, 3) unit normals from central differences over +-k pixels, facing the camera.

    Sensor depth is quantised and noisy: depth is median-filtered first and the normals
    smoothed after, or every pixel looks like a crease.
    """
    cv2 = require("cv2", "surface normals", "opencv-python-headless")
    z = cam_pts[..., 2].astype(np.float32)
    zs = cv2.medianBlur(z, 5).astype(np.float64)
    zs = np.where(valid & (zs > 0), zs, z)
    p = cam_pts * (zs / np.where(z > 0, z, 1.0))[..., None]
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, k:-k] = p[:, 2 * k:] - p[:, : -2 * k]
    dv[k:-k] = p[2 * k:] - p[: -2 * k]
    n = np.cross(du, dv)
    norm = np.sqrt(_dot(n, n))[..., None]
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 1e-12)
    n[_dot(n, p) > 0] *= -1.0  # towards the camera
    n = cv2.GaussianBlur(n.astype(np.float32), (0, 0), 1.0).astype(np.float64)
    norm = np.sqrt(_dot(n, n))[..., None]
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 1e-12)
    # differences across a silhouette mix two surfaces: no normal within k pixels of a depth jump
    ok = valid & ~cv2.dilate(edges.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)
    ok[:, :k] = ok[:, -k:] = ok[:k] = ok[-k:] = False
    n[~ok] = 0.0
    return n


def _crease(cam_pts: np.ndarray, normals: np.ndarray, k: int, cos_tol: float, min_length: int) -> np.ndarray:
    """(h, w) bool: pixels on a concave crease (normals across +-k pixels bend towards each other)."""
    out = np.zeros(normals.shape[:2], bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis] = slice(0, -2 * k)
        b[axis] = slice(2 * k, None)
        na, nb = normals[tuple(a)], normals[tuple(b)]
        d = cam_pts[tuple(b)] - cam_pts[tuple(a)]
        dn = _dot(d, d)
        both = (na[..., 2] != 0) & (nb[..., 2] != 0) & (dn > 1e-18)
        concave = _dot(nb - na, d) < 0
        bent = _dot(na, nb) < cos_tol
        hit = both & concave & bent
        mid = [slice(None)] * 2
        mid[axis] = slice(k, -k)
        out[tuple(mid)] |= hit
    # a crease between two objects is a line; isolated specks are sensor noise
    from scipy import ndimage

    labels, count = ndimage.label(out, structure=np.ones((3, 3)))
    if count:
        sizes = np.bincount(labels.ravel())
        out &= sizes[labels] >= min_length
    return out


def _jumps(depth: np.ndarray, cfg: SegmentConfig) -> np.ndarray:
    """(h, w) bool: pixels with a 4-neighbour farther in depth than the jump tolerance."""
    tol = cfg.jump + cfg.jump_rel * depth
    out = np.zeros(depth.shape, bool)
    dy = np.abs(np.diff(depth, axis=0)) > np.minimum(tol[1:], tol[:-1])
    dx = np.abs(np.diff(depth, axis=1)) > np.minimum(tol[:, 1:], tol[:, :-1])
    out[1:] |= dy
    out[:-1] |= dy
    out[:, 1:] |= dx
    out[:, :-1] |= dx
    return out


def _lab(color: np.ndarray) -> np.ndarray:
    cv2 = require("cv2", "colour segmentation", "opencv-python-headless")
    return cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2LAB).astype(np.float32) * [100 / 255, 1, 1] - [
        0, 128, 128]


# --------------------------------------------------------------------------- planes


def _fit_planes(points: np.ndarray, centre: np.ndarray, cfg: SegmentConfig) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Iterative RANSAC on (N, 3) world points; returns (normal, offset, inlier mask) per plane."""
    o3d = require("open3d", "support plane detection")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    down = np.asarray(pcd.voxel_down_sample(cfg.plane_voxel).points)
    o3d.utility.random.seed(cfg.seed)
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


# --------------------------------------------------------------------------- per-frame components


def _object_pixels(world: np.ndarray, valid: np.ndarray, depth: np.ndarray, planes: list[Plane], support: Plane,
                   cfg: SegmentConfig) -> np.ndarray:
    """(h, w) bool: pixels above the support, inside its extent, on and under no plane."""
    flat = world.reshape(-1, 3)
    tol = (cfg.tau_plane + cfg.tau_plane_rel * depth).reshape(-1)
    keep = valid.reshape(-1).copy()
    for plane in planes:
        dist = plane.distance(flat)
        inside = plane.inside(flat)
        keep &= ~(inside & (dist < tol))  # on the plane or under it (table legs, floor under the table)
    h = support.distance(flat)
    keep &= (h < cfg.max_height) & support.inside(flat)
    return keep.reshape(valid.shape)


def _split_by_colour(comp: np.ndarray, lab: np.ndarray, points: np.ndarray, normals: np.ndarray, cfg: SegmentConfig, ndimage
                     ) -> list[np.ndarray]:
    """Split one component mask in two when its colours form two distinct, coherent regions."""
    pix = lab[comp]
    if len(pix) < 40:
        return [comp]
    # 2-means on CIELAB, started from the darkest and brightest pixels
    centres = np.stack([pix[np.argmin(pix[:, 0])], pix[np.argmax(pix[:, 0])]])
    for _ in range(8):
        assign = np.argmin(((pix[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
        if assign.min() == assign.max():
            return [comp]
        centres = np.stack([pix[assign == j].mean(axis=0) for j in (0, 1)])
    if np.linalg.norm(centres[0] - centres[1]) < cfg.colour_split_delta:
        return [comp]
    parts = []
    for j in (0, 1):
        m = np.zeros_like(comp)
        m[comp] = assign == j
        labels, count = ndimage.label(m)
        if count == 0:
            return [comp]
        sizes = np.bincount(labels.ravel())[1:]
        if sizes.max() < cfg.colour_coherence * m.sum():
            return [comp]  # scattered (print, texture): one object with a pattern
        parts.append(labels == 1 + np.argmax(sizes))
    # only a concave seam (one object meeting another) splits; a convex or flat one (the rim of
    # a can, the printed face of a box) joins parts of one object
    grow = [ndimage.binary_dilation(p, iterations=2) for p in parts]
    side = [grow[1] & parts[0], grow[0] & parts[1]]
    if min(x.sum() for x in side) < 3:
        return [comp]
    n = [normals[x].mean(axis=0) for x in side]
    c = [points[x].mean(axis=0) for x in side]
    bend = np.degrees(np.arccos(np.clip(n[0] @ n[1] / (np.linalg.norm(n[0]) * np.linalg.norm(n[1]) + 1e-12), -1, 1)))
    if (n[1] - n[0]) @ (c[1] - c[0]) >= 0 or bend < cfg.colour_crease_deg:
        return [comp]
    return parts


def frame_components(world: np.ndarray, cam_pts: np.ndarray, color: np.ndarray, valid: np.ndarray,
                     planes: list[Plane], support: Plane, min_pixels: int, cfg: SegmentConfig) -> np.ndarray:
    """(h, w) int32 component ids (0 = background) of one subsampled frame."""
    from scipy import ndimage

    depth = cam_pts[..., 2]
    obj = _object_pixels(world, valid, depth, planes, support, cfg)
    k = cfg.normal_window
    jumps = _jumps(np.where(valid, depth, 0.0), cfg)
    normals = _normals(cam_pts, valid, k, jumps)
    cut = jumps | _crease(cam_pts, normals, k, np.cos(np.radians(cfg.crease_deg)), cfg.crease_min_length)
    core, count = ndimage.label(obj & ~cut)
    if count == 0:
        return np.zeros(obj.shape, np.int32)
    sizes = np.bincount(core.ravel())
    small = sizes < min_pixels
    small[0] = True
    core[small[core]] = 0
    lab = _lab(color)
    out = np.zeros(obj.shape, np.int32)
    n_out = 0
    boxes = ndimage.find_objects(core)
    for i in np.flatnonzero(~small):
        sl = _grow_box(boxes[i - 1], 3, obj.shape)
        for part in _split_by_colour(core[sl] == i, lab[sl], cam_pts[sl], normals[sl], cfg, ndimage):
            n_out += 1
            out[sl][part] = n_out
    if n_out == 0:
        return out
    # pixels on cuts and small specks join the nearest component when depth agrees
    rest = obj & (out == 0)
    if rest.any():
        dist, (ri, ci) = ndimage.distance_transform_edt(out == 0, return_indices=True)
        agree = np.abs(depth - depth[ri, ci]) < cfg.jump + cfg.jump_rel * depth
        take = rest & agree & (dist <= 2 * k + 1)
        out[take] = out[ri, ci][take]
    return _merge_and_ground(out, support.distance(world.reshape(-1, 3)).reshape(depth.shape), cfg, ndimage)


def _grow_box(box: tuple[slice, slice], r: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """A ``find_objects`` box grown by ``r`` pixels, clipped to the image."""
    return tuple(slice(max(b.start - r, 0), min(b.stop + r, n)) for b, n in zip(box, shape))


def _merge_and_ground(labels: np.ndarray, height: np.ndarray, cfg: SegmentConfig, ndimage) -> np.ndarray:
    """Join parts of one object, drop what rests on nothing; returns relabelled (h, w) int32 ids.

    A part that touches another in the image, reaches no higher than it and does not reach
    down as far is seen *inside* it (a cup's inner wall, a lid): one object. A stacked
    object reaches higher than the one below it and stays separate. Components that neither
    touch the support nor touch (through others) one that does float: background (a chair
    back behind the table).
    """
    boxes = ndimage.find_objects(labels)
    if not boxes:
        return labels
    r = cfg.normal_window + 2  # reaches across the cut lines between two parts
    ring = np.ones((2 * r + 1,) * 2, bool)
    stats, adjacent = {}, {}
    for i, box in enumerate(boxes, 1):
        if box is None:
            continue
        sl = _grow_box(box, r, labels.shape)
        own = labels[sl] == i
        h = height[sl][own]
        stats[i] = (np.percentile(h, 3), np.percentile(h, 97))
        grown = ndimage.binary_dilation(own, structure=ring)
        adjacent[i] = {int(j) for j in np.unique(labels[sl][grown]) if j and j != i}
    parent = {i: i for i in stats}

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for i in sorted(stats, key=lambda i: stats[i][1]):
        lo, hi = stats[i]
        hosts = [j for j in adjacent[i] if stats[j][1] + cfg.nest_tol >= hi and stats[j][0] + cfg.nest_tol < lo]
        if hosts:
            parent[i] = root(max(hosts, key=lambda j: stats[j][1] - stats[j][0]))
    # a round object's lowest visible point can be well above its contact: relative to its top too
    grounded = {i for i in stats if stats[i][0] < max(cfg.touch_height, cfg.touch_fraction * stats[i][1])}
    frontier = list(grounded)
    while frontier:
        i = frontier.pop()
        for j in adjacent[i]:
            if j not in grounded:
                grounded.add(j)
                frontier.append(j)
    lut = np.zeros(labels.max() + 1, np.int32)
    roots = sorted({root(i) for i in stats if root(i) in grounded or i in grounded})
    new_id = {r: n + 1 for n, r in enumerate(roots)}
    for i in stats:
        lut[i] = new_id.get(root(i), 0)
    return lut[labels]


# --------------------------------------------------------------------------- tracking


class _Tracker:
    """3D-overlap + Hungarian association of per-frame components to instances."""

    def __init__(self, T: int, cfg: SegmentConfig):
        self.cfg = cfg
        self.T = T
        self.points: list[np.ndarray] = []  # last seen world points per track
        self.velocity: list[np.ndarray] = []
        self.last: list[int] = []
        self.frames: list[dict[int, np.ndarray]] = []  # t -> (h, w) bool mask
        self.rng = np.random.default_rng(cfg.seed)

    def _sub(self, pts: np.ndarray) -> np.ndarray:
        if len(pts) > self.cfg.max_track_points:
            pts = pts[self.rng.choice(len(pts), self.cfg.max_track_points, replace=False)]
        return pts

    def update(self, t: int, labels: np.ndarray, world: np.ndarray) -> None:
        from scipy.optimize import linear_sum_assignment
        from scipy.spatial import cKDTree

        ids = [i for i in range(1, labels.max() + 1) if (labels == i).any()]
        comps = [self._sub(world[labels == i]) for i in ids]
        cost = np.ones((len(comps), len(self.points)))
        r = self.cfg.match_radius
        for j, (pts, vel, last) in enumerate(zip(self.points, self.velocity, self.last)):
            pred = pts + vel * (t - last)
            tree = cKDTree(pred)
            for i, cp in enumerate(comps):
                if np.linalg.norm(cp.mean(0) - pred.mean(0)) > 0.5:
                    continue  # far apart: skip the KD-tree query
                near_c = (tree.query(cp, distance_upper_bound=r)[0] < r).mean()
                near_t = (cKDTree(cp).query(pred, distance_upper_bound=r)[0] < r).mean()
                cost[i, j] = 1.0 - max(near_c, near_t)
        rows, cols = linear_sum_assignment(cost) if cost.size else ((), ())
        matched = {}
        for i, j in zip(rows, cols):
            if 1.0 - cost[i, j] >= self.cfg.min_overlap:
                matched[i] = j
        for i, (lab_id, cp) in enumerate(zip(ids, comps)):
            mask = labels == lab_id
            if i in matched:
                j = matched[i]
                dt = max(t - self.last[j], 1)
                self.velocity[j] = (cp.mean(0) - self.points[j].mean(0)) / dt
                self.points[j] = cp
                self.last[j] = t
                self.frames[j][t] = mask
            else:
                self.points.append(cp)
                self.velocity.append(np.zeros(3))
                self.last.append(t)
                self.frames.append({t: mask})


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
        noun, desc = labeller(frame.color[rows, cols], _to_world(cam, camera, t), up)
        index = counts.get(noun, 0)
        counts[noun] = index + 1
        names.append((f"{noun}_{index}", desc))
    return names


def _default_up(camera: Camera) -> np.ndarray:
    """Without a support plane, 'up' is the image's up direction (-Y) of the first camera, in world."""
    return camera.camera_to_world(0)[:3, :3] @ np.array([0.0, -1.0, 0.0])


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
        cam = _grid_points(depth, Ks)
        return cam, _to_world(cam, camera, t), valid, frame

    if seq.has_masks:
        return _from_given_masks(seq, camera, cfg, keys, grid, labeller)
    key_frames = [(g[1], g[2], g[0][..., 2]) for g in (grid(t) for t in keys)]
    planes, support = find_planes(key_frames, camera, keys, cfg)
    if support is None:
        return Decomposition([], planes, None, ["no support plane (table, floor) was found in the keyframes"])
    tracker = _Tracker(T, cfg)
    min_pixels = max(4, cfg.tau_area // (4 * s * s))
    for t in progress(range(T), "segmentation", total=T):
        cam, world, valid, frame = grid(t)
        labels = frame_components(world, cam, frame.color[::s, ::s], valid, planes, support, min_pixels, cfg)
        tracker.update(t, labels, world)
    min_frames = max(1, int(np.ceil(cfg.min_frames_share * T)))
    kept, dropped = [], []
    for j, frames in enumerate(tracker.frames):
        masks = np.zeros((T, H, W), bool)
        for t, m in frames.items():
            masks[t] = _upsample(m, s, seq[t].depth, cfg)
        area = int(masks.reshape(T, -1).sum(1).max())
        if area < cfg.tau_area:
            dropped.append(f"candidate {j}: largest mask {area} px < tau_area {cfg.tau_area}")
        elif len(frames) < min_frames:
            dropped.append(f"candidate {j}: seen in {len(frames)} frame(s) < {min_frames}")
        else:
            kept.append(masks)
    names = _name_tracks(seq, camera, kept, support.normal, labeller)
    tracks = [Track(label, masks, desc) for (label, desc), masks in zip(names, kept)]
    return Decomposition(tracks, planes, support, dropped)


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
