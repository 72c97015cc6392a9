"""Per-frame object components on the organised point grid (the core of :mod:`ovow.recon.segment`).

One subsampled RGB-D frame in, an id image out: pixels above the support and inside its
extent, split where neighbours jump in depth or fold into a concave crease (two objects
meeting); the pixels just above the table (an object's blurred foot, which bridges objects
standing close) connect nothing and join their object afterwards. Each component is cut
into colour regions (k-means), and two regions of distinct colours meeting at a concave
seam are two objects (a mug against a drill), as are two colours one above the other at a
level seam (a tube standing flush on a box). A level piece a few millimetres above the
table in a colour rare on it is a flat object (a plate thinner than the plane tolerance).
Then parts of one object are joined (a cup's inner wall, a tray's floor inside its rim or
its rim, a bowl's front wall cut off at the rim, all of the object's colour; two pieces of
one colour with an object in front of the gap between them), and components that rest on
nothing are dropped, as are those whose foot is not on the table in the image (a chair seat
behind the table at its height).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ovow.errors import require
from ovow.recon.geometry import depth_edges
from ovow.scene import Camera

if TYPE_CHECKING:  # pragma: no cover - typing only
    from ovow.recon.segment import Plane, SegmentConfig


# --------------------------------------------------------------------------- geometry helpers


def grid_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(h, w, 3) camera-frame points of a (subsampled) depth map with intrinsics K; z = 0 where invalid."""
    h, w = depth.shape
    u = (np.arange(w) - K[0, 2]) / K[0, 0]
    v = (np.arange(h) - K[1, 2]) / K[1, 1]
    return np.stack([u[None, :] * depth, v[:, None] * depth, depth], axis=-1)


def to_world(points: np.ndarray, camera: Camera, t: int) -> np.ndarray:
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


#: CIELAB weights when colours are compared: lightness counts half (shading makes one object light and
#: dark; chroma tells two objects apart)
LAB_WEIGHT = np.array([0.5, 1.0, 1.0])
#: share of a hole's edge pixels at a depth step above which the hole is seen through (the table through a handle)
_SEEN_THROUGH = 0.9


def colour_of(lab: np.ndarray) -> np.ndarray:
    """(3,) median colour of (..., 3) CIELAB pixels, weighted by :data:`LAB_WEIGHT` for comparing."""
    return np.median(np.asarray(lab).reshape(-1, 3), axis=0) * LAB_WEIGHT


def lab_colour(color: np.ndarray) -> np.ndarray:
    """(h, w, 3) float CIELAB (L in 0-100) of an RGB uint8 image."""
    cv2 = require("cv2", "colour segmentation", "opencv-python-headless")
    return cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2LAB).astype(np.float32) * [100 / 255, 1, 1] - [
        0, 128, 128]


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


def _colour_regions(comp: np.ndarray, lab: np.ndarray, cfg: SegmentConfig, ndimage) -> tuple[np.ndarray, int]:
    """(h, w) int region ids (0 outside ``comp``) of the colour groups of one component, and their count.

    k-means (OpenCV) into ``colour_groups`` colours, each colour's connected regions a region;
    regions under ``colour_min_region`` pixels (print, highlights) join the neighbour they border most.
    """
    cv2 = require("cv2", "colour segmentation", "opencv-python-headless")
    pix = (lab[comp] * LAB_WEIGHT).astype(np.float32)
    k = min(cfg.colour_groups, len(pix) // cfg.colour_min_region)
    regions = np.zeros(comp.shape, np.int32)
    if k < 2:
        regions[comp] = 1
        return regions, 1
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(cfg.seed)
    _, assign, _ = cv2.kmeans(pix, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    colours = np.zeros(comp.shape, np.int32)
    colours[comp] = assign.ravel() + 1
    n = 0
    for c in range(1, k + 1):
        lab_c, cnt = ndimage.label(colours == c)
        regions[lab_c > 0] = lab_c[lab_c > 0] + n
        n += cnt
    sizes = np.bincount(regions.ravel(), minlength=n + 1)
    for i in np.argsort(sizes[1:]) + 1:  # smallest first: specks join their surroundings
        own = regions == i
        if not 0 < own.sum() < cfg.colour_min_region:
            continue
        near = regions[ndimage.binary_dilation(own) & ~own]
        near = near[near > 0]
        regions[own] = np.bincount(near).argmax() if len(near) else 0
    ids = np.unique(regions[regions > 0])
    lut = np.zeros(n + 1, np.int32)
    lut[ids] = np.arange(1, len(ids) + 1)
    return lut[regions], len(ids)


def _seam_bend(a: np.ndarray, b: np.ndarray, points: np.ndarray, normals: np.ndarray, min_step: float, ndimage
               ) -> tuple[float | None, int]:
    """How the surface bends where masks ``a`` and ``b`` meet, in degrees (> 0 concave, <= 0 convex or
    flat), and the seam's length in pixels (the shorter of its two sides).

    ``inf``: the seam is a depth edge (no normals along it, and one side more than ``min_step``
    metres behind the other: one surface in front of another); None: the masks do not meet.
    """
    side = [ndimage.binary_dilation(b, iterations=2) & a, ndimage.binary_dilation(a, iterations=2) & b]
    seam = int(min(x.sum() for x in side))
    if seam < 3:
        return None, seam
    has_normal = [x & (normals[..., 2] != 0) for x in side]
    if min(h.sum() / x.sum() for h, x in zip(has_normal, side)) < 0.3:
        # no normals: a depth edge if one side lies behind the other, else a sharp fold (a brick's studs)
        step = abs(np.median(points[side[0]][:, 2]) - np.median(points[side[1]][:, 2]))
        return (np.inf if step > min_step else 0.0), seam
    n = [normals[h].mean(axis=0) for h in has_normal]
    c = [points[h].mean(axis=0) for h in has_normal]
    bend = np.degrees(np.arccos(np.clip(n[0] @ n[1] / (np.linalg.norm(n[0]) * np.linalg.norm(n[1]) + 1e-12), -1, 1)))
    return (float(bend) if (n[1] - n[0]) @ (c[1] - c[0]) < 0 else -float(bend)), seam


class _Joined:
    """Union-find over part ids: ``join(part, host)`` puts ``part``'s group under ``host``'s root."""

    def __init__(self, ids):
        self.parent = {i: i for i in ids}

    def root(self, i):
        while self.parent[i] != i:
            i = self.parent[i]
        return i

    def join(self, part, host) -> None:
        self.parent[self.root(part)] = self.root(host)

    def relabel(self, labels: np.ndarray) -> np.ndarray:
        """``labels`` (an id image over these ids, 0 = none) with each id replaced by its group's root."""
        lut = np.zeros(labels.max() + 1, np.int32)
        for i in self.parent:
            lut[i] = self.root(i)
        return lut[labels]


def _stacked(masks: list[np.ndarray], means: list[np.ndarray], regions: np.ndarray, i: int, j: int,
             height: np.ndarray, cfg: SegmentConfig, ndimage) -> tuple[int, int, float] | None:
    """(upper, lower, seam height) when colour regions ``i`` and ``j`` are an object standing flush on
    another of another colour, else None.

    They meet at a level seam (its heights above the support spread less than
    ``stack_seam_spread``) with one region above it, rising at least ``stack_rise`` over it (not a
    box's lit top face over its side) and resting on the other along ``stack_contact`` of its
    bottom outline, and the other below (all but ``stack_outliers`` of their pixels). A band of one colour round an object of another (a label) has the object's colour
    on its other side too: an upper region touching a region of the lower one's colour above
    the seam, or a lower one touching one of the upper's colour below it, is a band.
    """
    a, b = masks[i], masks[j]
    seam = (ndimage.binary_dilation(b) & a) | (ndimage.binary_dilation(a) & b)
    if seam.sum() < cfg.crease_min_length:
        return None
    lo, mid, hi = np.percentile(height[seam], [10, 50, 90])
    tol = cfg.stack_seam_spread
    if hi - lo > tol:
        return None
    upper, lower = (i, j) if np.median(height[a]) > np.median(height[b]) else (j, i)
    up, down = height[masks[upper]], height[masks[lower]]
    if np.percentile(up, 90) - mid < cfg.stack_rise:
        return None
    if (up < mid - tol).mean() > cfg.stack_outliers or (down > mid + tol).mean() > cfg.stack_outliers:
        return None
    # it rests on the lower one along most of its bottom outline (a drill's body overhangs its grip)
    outline = masks[upper] & ~ndimage.binary_erosion(masks[upper])
    bottom = outline & (height < mid + tol)
    if (bottom & ndimage.binary_dilation(masks[lower], iterations=2)).sum() < cfg.stack_contact * bottom.sum():
        return None

    def band(k: int, other: int, side: float) -> bool:
        """Whether region ``k`` touches a region of ``other``'s colour beyond the seam on ``side`` (+1 above, -1 below)."""
        near = {int(x) - 1 for x in np.unique(regions[ndimage.binary_dilation(masks[k], iterations=2)]) if x}
        return any(np.linalg.norm(means[m] - means[other]) < cfg.colour_edge_delta
                   and side * (np.median(height[masks[m]]) - mid) > tol for m in near - {upper, lower})

    return None if band(upper, lower, 1.0) or band(lower, upper, -1.0) else (upper, lower, float(mid))


def _split_by_colour(comp: np.ndarray, lab: np.ndarray, points: np.ndarray, normals: np.ndarray, height: np.ndarray,
                     cfg: SegmentConfig, ndimage) -> list[np.ndarray]:
    """One component mask split into objects: colour regions joined unless distinct and meeting at a concave seam.

    Regions of similar colour, or meeting at a flat or convex seam (a pattern, a label), are
    one object; two distinct colours meeting at a concave seam are two, and so are two
    less distinct ones (``colour_edge_delta``) meeting at a depth edge or one above the
    other at a level seam (:func:`_stacked`: a tube standing flush on a box).
    """
    if comp.sum() < 2 * cfg.colour_min_region:
        return [comp]
    regions, n = _colour_regions(comp, lab, cfg, ndimage)
    if n < 2:
        return [comp]
    masks = [regions == i for i in range(1, n + 1)]
    means = [colour_of(lab[m]) for m in masks]
    joins, apart = [], []
    for i in range(n):
        grown = ndimage.binary_dilation(masks[i], iterations=2)
        for j in {int(x) - 1 for x in np.unique(regions[grown]) if x and x - 1 > i}:
            delta = np.linalg.norm(means[i] - means[j])
            stack = _stacked(masks, means, regions, i, j, height, cfg, ndimage) if delta >= cfg.colour_edge_delta else None
            if stack is not None:
                apart.append(stack)  # nor may they be joined through their other neighbours
                continue
            bend, seam = _seam_bend(masks[i], masks[j], points, normals, cfg.jump, ndimage)
            if seam < cfg.crease_min_length and delta >= cfg.colour_split_delta:
                continue  # distinct colours that barely touch (a bottle's edge at a can's rim): nothing says they are one
            if bend is not None and bend == np.inf and delta >= cfg.colour_edge_delta:
                continue  # one surface in front of another of another colour (a mug before a can)
            # the more two colours differ, the less bend it takes to believe they are two objects
            min_bend = cfg.colour_crease_deg * cfg.colour_split_delta / max(delta, 1e-6)
            if bend is not None and delta >= cfg.colour_split_delta and bend >= min_bend:
                continue
            joins.append((delta, i, j))
    joined = _Joined(range(n))
    for _, i, j in sorted(joins):  # the most alike first, so each object's own regions are one before any seam between two
        ri, rj = joined.root(i), joined.root(j)
        if ri != rj and not any({joined.root(x), joined.root(y)} == {ri, rj} for x, y, _ in apart):
            joined.join(j, i)
    groups: dict[int, np.ndarray] = {}
    for i, m in enumerate(masks):
        groups[joined.root(i)] = groups.get(joined.root(i), np.zeros_like(comp)) | m
    # where one stands on the other the level seam, not the colours, parts them: the colour of a pixel or two
    # along it (shading, a blurred edge) would grow the lower object's mesh a spike up into the upper one
    for upper, lower, mid in apart:
        up, down = groups[joined.root(upper)], groups[joined.root(lower)]
        near = ndimage.binary_dilation(ndimage.binary_dilation(up) & down | ndimage.binary_dilation(down) & up,
                                       iterations=cfg.stack_band)
        rise, sink = near & down & (height > mid), near & up & (height < mid)
        up |= rise
        up &= ~sink
        down |= sink
        down &= ~rise
    return [g for g in groups.values() if g.any()]


def frame_components(world: np.ndarray, cam_pts: np.ndarray, color: np.ndarray, valid: np.ndarray,
                     planes: list[Plane], support: Plane, min_pixels: int, cfg: SegmentConfig) -> np.ndarray:
    """(h, w) int32 component ids (0 = background) of one subsampled frame."""
    from scipy import ndimage

    depth = cam_pts[..., 2]
    obj = _object_pixels(world, valid, depth, planes, support, cfg)
    obj = _fill_enclosed(obj, valid, depth, cfg, ndimage)
    k = cfg.normal_window
    jumps = depth_edges(np.where(valid, depth, 0.0), cfg.jump, cfg.jump_rel)
    normals = _normals(cam_pts, valid, k, jumps)
    cut = jumps | _crease(cam_pts, normals, k, np.cos(np.radians(cfg.crease_deg)), cfg.crease_min_length)
    height = support.distance(world.reshape(-1, 3)).reshape(depth.shape)
    # the skirt of pixels just above the table around every object (sensor blur at its foot, contact
    # shadows) bridges objects that stand close: the cores connect above it, the skirt joins them after
    core, count = ndimage.label(obj & ~cut & (height > cfg.core_height))
    sizes = np.bincount(core.ravel())
    small = sizes < min_pixels
    small[0] = True
    core[small[core]] = 0
    lab = lab_colour(color)
    out = np.zeros(obj.shape, np.int32)
    n_out = 0
    boxes = ndimage.find_objects(core)
    for i in np.flatnonzero(~small):
        sl = _grow_box(boxes[i - 1], 3, obj.shape)
        for part in _split_by_colour(core[sl] == i, lab[sl], cam_pts[sl], normals[sl], height[sl], cfg, ndimage):
            n_out += 1
            out[sl][part] = n_out
    # pixels on cuts and small specks join the nearest component when depth agrees
    rest = obj & (out == 0)
    if rest.any() and n_out:
        dist, (ri, ci) = ndimage.distance_transform_edt(out == 0, return_indices=True)
        agree = np.abs(depth - depth[ri, ci]) < cfg.jump + cfg.jump_rel * depth
        take = rest & agree & (dist <= 2 * k + 1)
        out[take] = out[ri, ci][take]
    # low pieces left over: the foot of the component they border most, else (a flat object) their own
    on_support = valid & (np.abs(height) < cfg.tau_plane + cfg.tau_plane_rel * depth)
    low, n_low = ndimage.label(obj & ~cut & (out == 0))
    # colours rare on the visible support are not the table's: a flat object lying on it
    rare = _rare_colour(lab, on_support, cfg)
    # ... unless it lies within an object's outline: that is the object's floor (a bowl's), see _fill_floors
    hulls = _hulls(out, ndimage)
    inside = np.zeros(out.shape, bool)
    for _, sl, hull in hulls:
        inside[sl] |= hull
    # ... and so is a level piece clear of the table's depth noise with a step at its border, whatever its colour
    # (robust std of the support's heights; a noisy sensor's is too large for a 5 mm plate, which then needs colour)
    sup = height[on_support]
    noise = 1.4826 * float(np.median(np.abs(sup - np.median(sup)))) if len(sup) else np.inf
    clear = height > max(cfg.flat_min_height, cfg.flat_noise_sigmas * noise)
    candidates = on_support & (height > cfg.flat_min_height) & (out == 0) & (rare | clear)
    flat = [p for p in _flat_objects(candidates, height, rare, on_support & ~candidates, min_pixels, cfg, ndimage)
            if inside[p].mean() < 0.5]
    for n, piece in enumerate(flat, n_low + 1):
        low[piece] = n
    ring = np.ones((2 * k + 3,) * 2, bool)
    for i, box in enumerate(ndimage.find_objects(low), 1):
        if box is None:
            continue
        sl = _grow_box(box, k + 1, obj.shape)
        piece = low[sl] == i
        if piece.sum() < min_pixels:
            continue
        near = out[sl][ndimage.binary_dilation(piece, structure=ring) & ~piece]
        near = near[near > 0]
        host = np.bincount(near).argmax() if len(near) else 0
        # a foot has its object's colour (so has a bracket's leg lying flat); a low piece of another colour is
        # a flat object (a board under a can), unless it lies on the support: the table seen through a hole
        # (a torus, a handle), which a level piece of a colour rare on the table is not
        if host and np.linalg.norm(colour_of(lab[sl][piece]) - colour_of(lab[out == host])) < cfg.colour_split_delta:
            out[sl][piece] = host
        elif i > n_low or on_support[sl][piece].mean() < 0.5:
            n_out += 1
            out[sl][piece] = n_out
    if not out.any():
        return out
    labels = _merge_and_ground(out, height, depth, rare, on_support, lab, cfg, ndimage)
    labels = _join_occluded(labels, cam_pts, height, lab, cfg, ndimage)
    labels = _join_necks(labels, cam_pts, lab, cfg, ndimage)
    return _fill_floors(labels, valid & (height < cfg.core_height), lab, cfg, ndimage)


def _fill_enclosed(obj: np.ndarray, valid: np.ndarray, depth: np.ndarray, cfg: SegmentConfig, ndimage) -> np.ndarray:
    """``obj`` with the holes it encloses filled, but those seen through.

    Flat parts enclosed by an object (a tray's floor, a cup's bottom) sit at the support's height
    and were taken for it; they meet the object's far wall without a depth step. The table seen
    through a mug's handle lies behind the handle all round: such a hole (a depth step of more than
    ``jump`` + ``jump_rel`` x depth to the object pixel beside it at ``_SEEN_THROUGH`` of its edge
    pixels) stays open, or the mask fills the loop and the tracker pulls the handle's outline onto a
    closed blob.
    """
    holes, count = ndimage.label(ndimage.binary_fill_holes(obj) & ~obj & valid)
    if count == 0:
        return obj
    tol = cfg.jump + cfg.jump_rel * depth
    edge, stepped = np.zeros(obj.shape, bool), np.zeros(obj.shape, bool)
    # an enclosed hole never reaches the image border, so the wrap of np.roll never pairs its pixels
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
        beside = (holes > 0) & np.roll(obj, shift, axis)
        edge |= beside
        stepped |= beside & (np.abs(depth - np.roll(depth, shift, axis)) > np.minimum(tol, np.roll(tol, shift, axis)))
    total = np.bincount(holes[edge], minlength=count + 1)
    fill = np.bincount(holes[stepped], minlength=count + 1) < _SEEN_THROUGH * np.maximum(total, 1)
    fill[0] = False
    return obj | fill[holes]


def _join_occluded(labels: np.ndarray, cam_pts: np.ndarray, height: np.ndarray, lab: np.ndarray, cfg: SegmentConfig,
                   ndimage) -> np.ndarray:
    """Join two pieces of one object cut apart in the image by an object in front of it (amodal join).

    A dumbbell behind a bottle shows as two pieces of its colour. Two pieces are joined when
    they have one colour, their facing ends are close in 3D (``amodal_gap``: an occluder's
    width) and at a consistent depth (``amodal_depth``), and the image line between those
    ends crosses (``amodal_cover``) pixels of other objects not behind them: the gap is
    explained by the occluder. Two objects side by side with the table or
    nothing nearer between them stay two.
    """
    ids = [int(i) for i in np.unique(labels) if i]
    if cfg.amodal_gap <= 0 or len(ids) < 3:
        return labels
    depth = cam_pts[..., 2]
    colour = {i: colour_of(lab[labels == i]) for i in ids}
    joined = _Joined(ids)
    nearest = {}
    for i in ids:
        dist, idx = ndimage.distance_transform_edt(labels != i, return_indices=True)
        nearest[i] = (dist, idx)
    for a in ids:
        for b in ids:
            if b <= a or joined.root(a) == joined.root(b) or np.linalg.norm(colour[a] - colour[b]) >= cfg.colour_split_delta:
                continue
            dist, idx = nearest[b]
            rows, cols = np.nonzero(labels == a)
            k = int(np.argmin(dist[rows, cols]))
            pa = (rows[k], cols[k])
            pb = (idx[0][pa], idx[1][pa])
            steps = int(np.ceil(dist[pa]))
            if steps < 3 or np.linalg.norm(cam_pts[pa] - cam_pts[pb]) > cfg.amodal_gap:
                continue
            if abs(depth[pa] - depth[pb]) > cfg.amodal_depth:
                continue
            line = np.round(np.linspace(pa, pb, steps + 1)[1:-1]).astype(int)
            on = labels[line[:, 0], line[:, 1]]
            z = depth[line[:, 0], line[:, 1]]
            # the occluder is not behind the hidden part (it may touch it: a box against a dumbbell's bar);
            # unlabelled pixels above the table at the ends' depth are the object itself (a cut line)
            front = (on > 0) & (on != a) & (on != b) & (z > 0) & (z < min(depth[pa], depth[pb]) + cfg.jump)
            seen = (on == 0) & (height[line[:, 0], line[:, 1]] > cfg.core_height) & (
                np.abs(z - 0.5 * (depth[pa] + depth[pb])) < cfg.amodal_depth)
            if front.any() and (front | seen).mean() >= cfg.amodal_cover:
                joined.join(b, a)
    return joined.relabel(labels)


def _join_necks(labels: np.ndarray, cam_pts: np.ndarray, lab: np.ndarray, cfg: SegmentConfig, ndimage) -> np.ndarray:
    """Join two pieces of one colour that meet in the image only along a neck (``neck_width``).

    A dumbbell seen along its bar shows the bar running into the weight in front of it: a
    depth jump of the weight's radius parts them, and nothing in this one view says the bar
    goes on behind. Two separate objects that one hides partly meet along the hiding one's
    outline, as long as the hidden one is wide; one touching a neighbour only through a
    part narrower than a finger, and wider elsewhere (each piece at least three contacts
    across, in pixels), is a bar, a handle or a stem of the same object.
    """
    ids = [int(i) for i in np.unique(labels) if i]
    if cfg.neck_width <= 0 or len(ids) < 2:
        return labels
    # metres per pixel per metre of depth (1 / fx of the working grid), from the grid's own rays
    with np.errstate(divide="ignore", invalid="ignore"):
        ray = np.diff(cam_pts[..., 0] / cam_pts[..., 2], axis=1)
    ray = ray[np.isfinite(ray)]
    if not len(ray):
        return labels
    pixel = float(np.median(ray))
    boxes = ndimage.find_objects(labels)
    colour = {i: colour_of(lab[labels == i]) for i in ids}
    area = {i: int((labels == i).sum()) for i in ids}
    joined = _Joined(ids)
    for a in ids:
        sl = _grow_box(boxes[a - 1], 2, labels.shape)
        own = labels[sl] == a
        grown = ndimage.binary_dilation(own)
        for b in {int(x) for x in np.unique(labels[sl][grown & ~own]) if x > a}:
            if np.linalg.norm(colour[a] - colour[b]) >= cfg.colour_edge_delta:
                continue
            other = labels[sl] == b
            side_a, side_b = own & ndimage.binary_dilation(other), other & grown
            contact = int(min(side_a.sum(), side_b.sum()))
            z = float(np.median(cam_pts[sl][..., 2][side_a | side_b]))
            if contact * z * pixel <= cfg.neck_width and min(area[a], area[b]) >= (3 * contact) ** 2:
                joined.join(b, a)
    return joined.relabel(labels)


def _rare_colour(lab: np.ndarray, common: np.ndarray, cfg: SegmentConfig) -> np.ndarray:
    """(h, w) bool: pixels whose colour is rare among the ``common`` pixels.

    Rare: its colour bin holds under ``flat_rare_share`` as many of them as the fullest bin
    (the table's main colour), so a flat object's own colour stays rare however much of the
    visible table it covers.

    Colours are binned twice, the second grid shifted by half a bin: a table colour near a bin
    edge of one grid is inside a bin of the other, so only a colour rare in both is rare.
    """
    pix = lab * LAB_WEIGHT / cfg.flat_colour_bin
    rare = np.ones(lab.shape[:2], bool)
    for shift in (0.0, 0.5):
        key = np.floor(pix + shift).astype(np.int64) + 64  # weighted CIELAB / bin stays within +-64 bins
        flat = (key[..., 0] * 128 + key[..., 1]) * 128 + key[..., 2]
        bins, counts = np.unique(flat[common], return_counts=True)
        share = np.zeros(flat.shape)
        pos = np.clip(np.searchsorted(bins, flat), 0, len(bins) - 1)
        hit = bins[pos] == flat if len(bins) else np.zeros(flat.shape, bool)
        share[hit] = counts[pos[hit]] / max(counts.max(initial=0), 1)
        rare &= share < cfg.flat_rare_share
    return rare


def _flat_objects(candidates: np.ndarray, height: np.ndarray, rare: np.ndarray, table: np.ndarray, min_pixels: int,
                  cfg: SegmentConfig, ndimage) -> list[np.ndarray]:
    """Masks of flat objects lying on the support (a plate thinner than tau_plane, taken for the table).

    ``candidates``: pixels on the support, a little above it, of a colour rare on it (``rare``)
    or clear of its depth noise; ``table``: the support's other pixels.

    Under a noisy depth, height alone cannot tell a 5 mm plate from the table; its colour can:
    pixels a little above the support (``flat_min_height``) whose colour is rare on the visible
    support, connected, not specks and level (``flat_max_spread``), are an object lying on it.
    An object's foot (its wall sloping up from the table) and a shadow on a real table under a
    noisy depth are not level; the table seen through a hole (a torus) has the table's colours.
    Under a clean depth a piece of the table's colours counts too when the table around it is
    lower (``flat_step_share`` of its height): a step, not a support plane fitted a little off.
    """
    if not candidates.any():
        return []
    pieces, count = ndimage.label(candidates)
    sizes = np.bincount(pieces.ravel())
    out = []
    for i in range(1, count + 1):
        if sizes[i] < min_pixels:
            continue
        piece = pieces == i
        lo, hi = np.percentile(height[piece], [10, 90])
        if hi - lo >= cfg.flat_max_spread:
            continue
        if rare[piece].mean() < 0.5:
            ring = ndimage.binary_dilation(piece, iterations=2) & ~piece & table
            if not ring.any() or np.median(height[ring]) > cfg.flat_step_share * np.median(height[piece]):
                continue
        out.append(piece)
    return out


def _hulls(labels: np.ndarray, ndimage) -> list[tuple[int, tuple[slice, slice], np.ndarray]]:
    """Per component: (id, box, bool image convex hull within the box)."""
    cv2 = require("cv2", "floor filling", "opencv-python-headless")
    out = []
    for i, box in enumerate(ndimage.find_objects(labels), 1):
        if box is None:
            continue
        sl = _grow_box(box, 2, labels.shape)
        rows, cols = np.nonzero(labels[sl] == i)
        hull = np.zeros(labels[sl].shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(np.stack([cols, rows], axis=1).astype(np.int32)), 1)
        out.append((i, sl, hull.astype(bool)))
    return out


def _fill_floors(labels: np.ndarray, low: np.ndarray, lab: np.ndarray, cfg: SegmentConfig, ndimage) -> np.ndarray:
    """Give each object the low pixels it encloses in the image (a bowl's floor, taken for the table).

    A bowl seen from above shows its floor at the table's height, and the rim in front of it
    is thin: the floor is not a hole of the object, only of its convex hull. Low pixels inside
    the hull whose surroundings are mostly the object (``floor_share``) are its floor, unless
    they have the table's colours (those of the low pixels outside every object's hull): the
    table seen through a torus's hole.
    """
    out = labels.copy()
    hulls = _hulls(labels, ndimage)
    inside = np.zeros(labels.shape, bool)
    for _, sl, hull in hulls:
        inside[sl] |= hull
    rare = _rare_colour(lab, low & ~inside & (labels == 0), cfg)
    for i, sl, hull in hulls:
        pieces, count = ndimage.label(hull & low[sl] & (labels[sl] == 0))
        for j in range(1, count + 1):
            piece = pieces == j
            ring = ndimage.binary_dilation(piece, iterations=2) & ~piece
            if ring.any() and (labels[sl][ring] == i).mean() >= cfg.floor_share and rare[sl][piece].mean() >= cfg.floor_rare:
                out[sl][piece] = i
    return out


def _grow_box(box: tuple[slice, slice], r: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """A ``find_objects`` box grown by ``r`` pixels, clipped to the image."""
    return tuple(slice(max(b.start - r, 0), min(b.stop + r, n)) for b, n in zip(box, shape))


def _solidity(mask: np.ndarray) -> float:
    """Area of ``mask`` over the area of its convex hull in the image."""
    cv2 = require("cv2", "shape analysis", "opencv-python-headless")
    rows, cols = np.nonzero(mask)
    hull = cv2.convexHull(np.stack([cols, rows], axis=1).astype(np.int32))
    return len(rows) / max(cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0, 1.0)


def _support_region(on_support: np.ndarray, ndimage) -> np.ndarray:
    """(h, w) bool: the image's convex hull of the support's large visible pieces.

    An object on the table has its foot on the table in the image too; a piece of a chair
    seat behind the table, at the table's height, has its foot beyond the table's far edge.
    Pieces under a fifth of the largest (a coplanar chair seat, specks) do not count.
    """
    cv2 = require("cv2", "support region", "opencv-python-headless")
    labels, count = ndimage.label(on_support)
    out = np.zeros(on_support.shape, np.uint8)
    if count == 0:
        return out.astype(bool)
    sizes = np.bincount(labels.ravel())[1:]
    big = np.isin(labels, 1 + np.flatnonzero(sizes >= 0.2 * sizes.max()))
    rows, cols = np.nonzero(big)
    hull = cv2.convexHull(np.stack([cols, rows], axis=1).astype(np.int32))
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)


def _merge_and_ground(labels: np.ndarray, height: np.ndarray, depth: np.ndarray, rare: np.ndarray,
                      on_support: np.ndarray, lab: np.ndarray, cfg: SegmentConfig, ndimage) -> np.ndarray:
    """Join parts of one object, drop what rests on nothing; returns relabelled (h, w) int32 ids.

    A part that touches another in the image, reaches no higher than it and does not reach
    down as far is seen *inside* it (a cup's inner wall, a lid) and, being the same object,
    has its colour: one object (a can of another colour in a bowl stays apart), unless it
    stands in front of the other along their border (a can before a bottle, its foot hidden
    by a third object: what is seen inside another lies behind its near rim, or level with
    it); so is a part whose surroundings are mostly other parts (a tray's floor within its rim). A stacked
    object reaches higher than the one below it and stays separate. A component rests on the
    support when its lowest points are near the support's height *and* it borders visible
    support pixels in the image; components that neither rest nor touch (through others)
    one that does float: background (a chair back at table height behind the table).
    """
    boxes = ndimage.find_objects(labels)
    if not boxes:
        return labels
    r = cfg.normal_window + 2  # reaches across the cut lines between two parts
    ring = np.ones((2 * r + 1,) * 2, bool)
    table = _support_region(on_support, ndimage)
    stats, adjacent, borders, enclosed, colour, over, reach = {}, {}, {}, {}, {}, {}, {}
    for i, box in enumerate(boxes, 1):
        if box is None:
            continue
        sl = reach[i] = _grow_box(box, r, labels.shape)
        own = labels[sl] == i
        h = height[sl][own]
        stats[i] = (np.percentile(h, 3), np.percentile(h, 97))
        foot = own & (height[sl] < stats[i][0] + cfg.touch_height)
        over[i] = table[sl][foot].mean() >= 0.5 if foot.any() else False
        colour[i] = colour_of(lab[sl][own])
        grown = ndimage.binary_dilation(own, structure=ring)
        adjacent[i] = {int(j) for j in np.unique(labels[sl][grown]) if j and j != i}
        ring_px = grown & ~own
        enclosed[i] = (labels[sl][ring_px] > 0).mean() >= cfg.enclosed_share if ring_px.any() else False
        borders[i] = int((grown & on_support[sl]).sum()) >= cfg.min_support_contact
    joined = _Joined(stats)
    root = joined.root

    def in_front(i: int, j: int) -> bool:
        """Part ``i`` is nearer than part ``j`` where they meet: a depth edge, ``i`` before ``j``."""
        # both parts' boxes grown by the ring: the dilations below stay within it
        box = tuple(slice(min(p.start, q.start), max(p.stop, q.stop)) for p, q in zip(reach[i], reach[j]))
        a, b = labels[box] == i, labels[box] == j
        near_a = a & ndimage.binary_dilation(b, structure=ring)
        near_b = b & ndimage.binary_dilation(a, structure=ring)
        if not near_a.any() or not near_b.any():
            return False
        d_a, d_b = float(np.median(depth[box][near_a])), float(np.median(depth[box][near_b]))
        return d_b - d_a > cfg.jump + cfg.jump_rel * d_a

    def table_coloured(i: int) -> bool:
        """Part ``i`` has the visible support's colour (``rare``: colours rare on it): table pixels just
        above the plane's tolerance along an object's outline, or mixed depth pixels behind its edge."""
        return float(rare[reach[i]][labels[reach[i]] == i].mean()) < cfg.floor_rare

    for i in sorted(stats, key=lambda i: stats[i][1]):
        lo, hi = stats[i]
        hosts = [j for j in adjacent[i] if stats[j][1] + cfg.nest_tol >= hi and stats[j][0] + cfg.nest_tol < lo
                 and np.linalg.norm(colour[i] - colour[j]) < cfg.colour_split_delta and not in_front(i, j)]
        if hosts:
            joined.join(i, max(hosts, key=lambda j: stats[j][1] - stats[j][0]))
    area = {i: int((labels == i).sum()) for i in stats}
    for i in stats:
        # a smaller part of the host's colour, no higher (or as high as a rim: a tray's rim cut off from
        # its floor), that fills in the host's outline is part of it (a bowl's front wall cut off from
        # its inside at the rim); a neighbour that sticks out is not, nor one wholly below the host's
        # lowest points (what it stands on flush, split off by colour: _stacked), nor one the host stands in
        # front of (a cone behind a bowl of its colour), unless it has the table's colour (a strip of table
        # along a real container's outline, just above the plane's tolerance: it would become an object)
        hosts = [j for j in adjacent[i] if area[j] > 2 * area[i] and stats[i][1] <= stats[j][1] + cfg.rim_rise
                 and stats[i][1] > stats[j][0] + cfg.stack_seam_spread
                 and np.linalg.norm(colour[i] - colour[j]) < cfg.colour_split_delta
                 and _solidity((labels == i) | (labels == j)) >= _solidity(labels == j) - cfg.solidity_drop
                 and not (in_front(j, i) and not table_coloured(i))]
        if hosts and root(i) != root(hosts[0]):
            joined.join(i, max(hosts, key=lambda j: area[j]))
    for i in stats:
        if enclosed[i]:  # a part surrounded by others (a tray's floor inside its rim pieces) joins them all
            for j in adjacent[i]:
                # ... if no higher than them: what rises above its surroundings stands on them (a can on a board)
                if (root(j) != root(i) and stats[i][1] <= stats[j][1] + cfg.nest_tol
                        and np.linalg.norm(colour[i] - colour[j]) < cfg.colour_split_delta):
                    joined.join(j, i)
    # a round object's lowest visible point can be well above its contact: relative to its top too
    reach = {i: max(cfg.touch_height, min(cfg.touch_fraction * stats[i][1], cfg.touch_max)) for i in stats}
    grounded = {i for i in stats if stats[i][0] < reach[i] and borders[i] and over[i]}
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
