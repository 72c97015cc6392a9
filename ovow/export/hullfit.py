"""Fit collision hulls against their neighbours, so objects at rest together do not interpenetrate.

A convex decomposition approximates each mesh on its own: a hull spans the concavities
it covers and sticks out of the surface where it is coarse. Two objects that touch, or
stand one on the other, can then collide deeper than their meshes do (on a touching
pair the meshes share under 1 % of a volume while their CoACD hulls interpenetrate by
0.7 cm, a plain convex hull by 1.3 cm), and the contact solver pushes them apart: the
pair tips over although the reconstruction is consistent.

For every pair of hulls of two objects at rest together that overlap while their meshes
do not (or barely: a sunk or misplaced object is a real interpenetration, left for
``ovow verify`` to report), the separating
direction of least penetration is found (separating axis test over the face normals of
both hulls and the cross products of their edges), and each hull is clipped by the plane
half-way through the overlap, each losing half of it: a convex hull clipped by a plane
stays convex, and the pair ends in contact, not in overlap. Pairs at rest together are
static-static (at their one pose) and any object with a mover at the first frame (the
exported model's default state, where ``ovow verify`` starts at rest) and at the frames
where both are at rest (a simulation started from those keyframes).

A deformable is simulated through its own surface (a flex), which does not give way at
the start: the hulls of a solid are fitted to it alone. The overlap stage cut the solid's
mesh by the deformable (:func:`ovow.recon.overlap.cut_by_deformables`), which leaves a dent
where the soft body bulges into it, and a convex hull spans the dent: deformable seed 8's
wall had hulls 5-7 mm into its sponge over the whole contact, though its mesh only touched
it, and the flex sprang out and tipped the wall 8-25 deg. Each hull holding points of the
deformable's first-frame surface deeper than ``min_depth`` is clipped by the plane, among its
own faces pushed inwards, that frees them with the least depth (:func:`clip_off_points`),
unless the two meshes themselves overlap (a real interpenetration, as between solids).

Fitting is cheap (milliseconds per pair) and depends on the poses, so it runs on every
call and is not cached; the cached decomposition stays a function of the mesh alone.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ovow.scene import Motion, Scene, rotation_angle_deg

#: most edge-pair cross products tried as separating axes (plain convex hulls of scans have thousands of edges)
MAX_EDGE_AXES = 100_000
#: candidate axes projected at once
AXES_PER_BLOCK = 4096


@dataclass(frozen=True)
class HullFitConfig:
    """When two objects' hulls are fitted against each other."""

    #: overlap depth (m) below which a hull pair is left as it is: a contact, not an overlap
    min_depth: float = 2e-4
    #: a mover is at rest at a frame when its centre moves less than this (m) to both neighbouring frames
    rest_translation: float = 1e-3
    #: ... and it turns less than this (deg)
    rest_rotation_deg: float = 0.5
    #: a clipped hull with less than this fraction of its volume left is dropped (a sliver)
    min_volume_fraction: float = 1e-3
    #: meshes sharing more than this fraction of the smaller one's volume interpenetrate for real
    #: (a sunk or misplaced object): their hulls are not fitted, so ``ovow verify`` still reports it
    max_shared: float = 0.03


def _faces_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    return n[length > 1e-12] / length[length > 1e-12, None]


def _edges(f: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def separating_plane(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Direction of least penetration between two convex hulls, and where to cut.

    The candidate axes are the face normals of both hulls and, when there are at most
    :data:`MAX_EDGE_AXES` of them, the cross products of their edges (the separating axis
    theorem's complete set); without the edge axes the depth found can only be larger,
    so a clip by it still separates the pair.

    Parameters
    ----------
    va, vb : (n, 3) float64 hull vertices, one world frame, metres
    fa, fb : (m, 3) int64 hull faces

    Returns
    -------
    normal : (3,) unit vector pointing from hull a to hull b
    offset : the plane ``normal . x = offset`` half-way through the overlap
    depth : overlap along ``normal`` (m); <= 0 when the hulls are apart
    """
    axes = [_faces_normals(va, fa), _faces_normals(vb, fb)]
    ea, eb = _edges(fa), _edges(fb)
    if len(ea) * len(eb) <= MAX_EDGE_AXES:
        da, db = va[ea[:, 1]] - va[ea[:, 0]], vb[eb[:, 1]] - vb[eb[:, 0]]
        cross = np.cross(da[:, None, :], db[None, :, :]).reshape(-1, 3)
        length = np.linalg.norm(cross, axis=1)
        keep = length > 1e-9 * max(1e-12, float(length.max(initial=0.0)))
        axes.append(cross[keep] / length[keep, None])
    n = np.unique(np.round(np.concatenate(axes), 6), axis=0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = np.concatenate([n, -n])
    best = (np.inf, 0, 0.0, 0.0)
    for lo in range(0, len(n), AXES_PER_BLOCK):  # blocks bound the memory of the projections
        block = n[lo : lo + AXES_PER_BLOCK]
        top_a, bottom_b = (va @ block.T).max(axis=0), (vb @ block.T).min(axis=0)
        depth = top_a - bottom_b  # hull a below hull b along each axis
        k = int(np.argmin(depth))
        if depth[k] < best[0]:
            best = (float(depth[k]), lo + k, float(top_a[k]), float(bottom_b[k]))
    depth, k, top_a, bottom_b = best
    return n[k], 0.5 * (top_a + bottom_b), depth


def clip_hull(v: np.ndarray, f: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of a convex hull with ``normal . x <= offset`` as a closed convex hull, or None when empty."""
    from ovow.export.collision import _convex_hull

    s = v @ normal - offset
    keep = s <= 0
    if keep.all():
        return v, f
    if not keep.any():
        return None
    e = _edges(f)
    cut = e[keep[e[:, 0]] != keep[e[:, 1]]]
    t = s[cut[:, 0]] / (s[cut[:, 0]] - s[cut[:, 1]])
    crossing = v[cut[:, 0]] + t[:, None] * (v[cut[:, 1]] - v[cut[:, 0]])
    return _convex_hull(np.concatenate([v[keep], crossing]))


def clip_off_points(v: np.ndarray, f: np.ndarray, points: np.ndarray, min_depth: float
                    ) -> tuple[np.ndarray, np.ndarray] | None | bool:
    """The convex hull (v, f) clipped so that no point of ``points`` lies deeper than ``min_depth`` in it.

    Of the hull's face planes, the one that frees every such point when pushed inwards by the
    least is pushed to the shallowest of them (a hull spanning a dent loses the slab over it).
    Returns the clipped hull, None when nothing is left, or False when no point was inside.
    """
    n = _faces_normals(v, f)
    d = (v @ n.T).max(axis=0)  # each face's plane offset: a convex hull lies below all of its face planes
    lo, hi = v.min(0) - min_depth, v.max(0) + min_depth
    near = points[((points >= lo) & (points <= hi)).all(axis=1)]
    if not len(near):
        return False
    depth = d[None, :] - near @ n.T  # (P, F) distance inside each face plane; all > 0 inside the hull
    inside = near[depth.min(axis=1) > min_depth]
    if not len(inside):
        return False
    push = (d[None, :] - inside @ n.T).max(axis=0)  # how far face k must move in to free them all
    k = int(np.argmin(push))
    return clip_hull(v, f, n[k], d[k] - push[k])


def rest_frames(poses: np.ndarray, config: HullFitConfig) -> np.ndarray:
    """(T,) bool: frames at which an object with these poses (T, 4, 4) is at rest."""
    T = len(poses)
    if T == 1:
        return np.ones(1, bool)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("tji,tjk->tik", poses[:-1, :3, :3], poses[1:, :3, :3])
    still = (step < config.rest_translation) & (rotation_angle_deg(rel) < config.rest_rotation_deg)
    before = np.concatenate([[True], still])
    after = np.concatenate([still, [True]])
    return before & after


def _world(hulls, pose: np.ndarray) -> list[np.ndarray]:
    return [v @ pose[:3, :3].T + pose[:3, 3] for v, _ in hulls]


def _pair_frames(a, b, rest: dict[str, np.ndarray]) -> list[int]:
    """Frames at which two objects rest together (and frame 0), one per distinct relative pose."""
    if a.motion == Motion.STATIC and b.motion == Motion.STATIC:
        return [0]
    both = np.flatnonzero(rest[a.label] & rest[b.label])
    both = np.concatenate([[0], both[both > 0]])
    frames, seen = [], set()
    for t in both:
        rel = np.linalg.inv(a.poses[t]) @ b.poses[t]
        key = tuple(np.round(rel[:3].ravel(), 4))
        if key not in seen:
            seen.add(key)
            frames.append(int(t))
    return frames


def fit_hulls(scene: Scene, hulls: dict, config: HullFitConfig | None = None) -> dict:
    """``{label: HullSet}`` with every overlapping hull pair of objects at rest together clipped apart.

    Parameters
    ----------
    scene : the scene whose poses place the hulls (normally after assembly)
    hulls : ``{label: HullSet}``, object frame (from :func:`ovow.export.collision.scene_hulls`)
    config : :class:`HullFitConfig`

    Returns
    -------
    A new dict; a fitted :class:`HullSet` lists in ``clipped_by`` the labels it was fitted against.
    Deformables are left as they are (a flex collides through its own surface); the hulls of the
    others are clipped off a deformable's surface at the first frame.
    """
    from ovow.export.collision import _hull_volume

    config = config or HullFitConfig()
    rigid = [inst for inst in scene.instances if inst.motion != Motion.DEFORMABLE and inst.label in hulls]
    current = {inst.label: [(np.asarray(v), np.asarray(f)) for v, f in hulls[inst.label].hulls] for inst in rigid}
    volume0 = {label: [_hull_volume(v, f) for v, f in hs] for label, hs in current.items()}
    rest = {inst.label: rest_frames(inst.poses, config) for inst in rigid}
    clipped: dict[str, set[str]] = {inst.label: set() for inst in rigid}
    for ia, a in enumerate(rigid):
        for b in rigid[ia + 1 :]:
            for t in _pair_frames(a, b, rest):
                if _meshes_overlap(a, b, t, config.max_shared):
                    continue  # a real interpenetration, not a hull's: left for verify to report
                for label in _fit_pair(a, b, t, current, config):
                    clipped[label].add(b.label if label == a.label else a.label)
    for soft in (inst for inst in scene.instances if inst.motion == Motion.DEFORMABLE):
        surface = soft.world_vertices(0)
        for a in rigid:
            if _meshes_overlap(a, soft, 0, config.max_shared):
                continue  # the soft body is really inside the solid: left for verify to report
            if _clip_off_deformable(a, surface, current, config):
                clipped[a.label].add(soft.label)
    out = dict(hulls)
    for inst in rigid:
        if not clipped[inst.label]:
            continue
        kept = [
            h for h, v0 in zip(current[inst.label], volume0[inst.label])
            if h is not None and _hull_volume(*h) > config.min_volume_fraction * v0
        ]
        if kept:  # an object is never left without collision geometry
            out[inst.label] = replace(hulls[inst.label], hulls=tuple(kept), clipped_by=tuple(sorted(clipped[inst.label])))
    return out


def _meshes_overlap(a, b, t: int, max_shared: float) -> bool:
    """Whether the meshes of ``a`` and ``b`` at frame ``t`` share more than ``max_shared`` of the smaller volume."""
    wa, wb = a.world_vertices(t), b.world_vertices(t)
    if (wa.max(0) < wb.min(0)).any() or (wb.max(0) < wa.min(0)).any():
        return False
    if not (a.mesh.watertight and b.mesh.watertight):
        return False  # no volume to compare: the hulls decide
    from ovow.solids import shared_fraction

    return shared_fraction(wa, a.mesh.faces, wb, b.mesh.faces, "hull fitting") > max_shared


def _fit_pair(a, b, t: int, current: dict, config: HullFitConfig) -> set[str]:
    """Clip the overlapping hulls of ``a`` and ``b`` at frame ``t`` in place; the labels changed."""
    pa, pb = a.poses[t], b.poses[t]
    changed: set[str] = set()
    for i in range(len(current[a.label])):
        for j in range(len(current[b.label])):
            ha, hb = current[a.label][i], current[b.label][j]
            if ha is None or hb is None:
                continue
            wa, wb = _world([ha], pa)[0], _world([hb], pb)[0]
            if (wa.max(0) < wb.min(0)).any() or (wb.max(0) < wa.min(0)).any():
                continue
            normal, offset, depth = separating_plane(wa, ha[1], wb, hb[1])
            if depth <= config.min_depth:
                continue
            # the plane in each object's frame: n . (R p + t) = c  <=>  (R^T n) . p = c - n . t
            na, nb = pa[:3, :3].T @ normal, pb[:3, :3].T @ normal
            current[a.label][i] = clip_hull(*ha, na, offset - normal @ pa[:3, 3])
            current[b.label][j] = clip_hull(*hb, -nb, -(offset - normal @ pb[:3, 3]))
            changed |= {a.label, b.label}
    return changed


def _clip_off_deformable(a, surface: np.ndarray, current: dict, config: HullFitConfig) -> bool:
    """Clip the hulls of ``a`` at the first frame off a deformable's surface points (world); whether any changed."""
    pose = a.poses[0]
    local = (surface - pose[:3, 3]) @ pose[:3, :3]  # the points in a's frame
    changed = False
    for i, h in enumerate(current[a.label]):
        if h is None:
            continue
        out = clip_off_points(*h, local, config.min_depth)
        if out is not False:
            current[a.label][i] = out
            changed = True
    return changed
