"""Contact projection (paper eq. 11-12) and inter-object support (eq. 13) in a gravity-aligned world.

The world here is already aligned (ground z = 0, +Z up), so the signed distance to the
ground of a point is its z. Corrections move objects along the gravity axis only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ovow.errors import require
from ovow.scene import Mesh


def mesh_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (F, 3) and area-weighted unit vertex normals (V, 3) of a triangle mesh."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], cross)
    fn = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    return fn, vn


class ContactCloud:
    """The points of one object that take part in contact (its bottom set, its support surface).

    ``n_points`` area-uniform surface samples, plus the vertices of a coarse mesh (no more
    vertices than samples) so its corners are exact. Uniform samples, not vertices, make
    the bottom set of eq. 11 a fraction of the surface whatever the tessellation (a CAD
    cylinder's flat cap has no vertices inside its rim), and keep the cost per frame
    independent of the mesh size. Samples are kept as barycentric coordinates, so a
    deformable object's samples follow its surface from frame to frame.

    Parameters
    ----------
    mesh : the object's mesh (object frame, metres)
    n_points : surface samples
    seed : sampling seed
    """

    def __init__(self, mesh: Mesh, n_points: int, seed: int):
        trimesh = require("trimesh", "contact sampling")
        self.faces = mesh.faces
        tm = mesh.to_trimesh()
        points, self._face = trimesh.sample.sample_surface(tm, n_points, seed=seed)
        self._bary = trimesh.triangles.points_to_barycentric(tm.triangles[self._face], points)
        self._with_vertices = len(mesh.vertices) <= n_points
        area = float(tm.area)
        n = n_points + (len(mesh.vertices) if self._with_vertices else 0)
        #: typical distance (m) between neighbouring contact points: how far off the
        #: nearest point may lie sideways and still be "directly below"
        self.spacing = float(2.0 * np.sqrt(area / n))
        self._rigid: LocalCloud | None = None

    def points_normals(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (P, 3) and outward unit normals (P, 3) in the object frame for these vertices (V, 3)."""
        fn, vn = mesh_normals(vertices, self.faces)
        tri = vertices[self.faces[self._face]]
        samples = np.einsum("pk,pkd->pd", self._bary, tri)
        if not self._with_vertices:
            return samples, fn[self._face]
        return np.concatenate([vertices, samples]), np.concatenate([vn, fn[self._face]])

    def local(self, vertices: np.ndarray, rigid: bool) -> LocalCloud:
        """The object-frame cloud for these vertices; a rigid shape's is built once."""
        if rigid and self._rigid is not None:
            return self._rigid
        cloud = LocalCloud(*self.points_normals(vertices), self.spacing)
        if rigid:
            self._rigid = cloud
        return cloud


@dataclass
class LocalCloud:
    """Contact points of an object in its own frame; the support structure is built on first use."""

    points: np.ndarray
    """(P, 3) object frame, metres"""
    normals: np.ndarray
    """(P, 3) outward unit normals, object frame"""
    spacing: float
    """typical neighbour distance (m)"""
    _corners: np.ndarray | None = field(default=None, repr=False)
    _upward: tuple | None = field(default=None, repr=False)

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the object-frame bounding box (cached: reductions over P points add up)."""
        if self._corners is None:
            lo, hi = self.points.min(axis=0), self.points.max(axis=0)
            self._corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return self._corners

    def upward(self, R: np.ndarray, t: np.ndarray, min_normal_z: float):
        """The upward-facing points at pose (R, t): a KD-tree on their world xy, their world points
        (U, 3) and unit normals (U, 3). Kept for the last pose, so a static support builds it once."""
        key = (R.tobytes(), t.tobytes(), min_normal_z)
        if self._upward is None or self._upward[0] != key:
            from scipy.spatial import cKDTree

            normals = self.normals @ R.T
            up = normals[:, 2] >= min_normal_z
            points = self.points[up] @ R.T + t
            self._upward = (key, cKDTree(points[:, :2]) if up.any() else None, points, normals[up])
        return self._upward[1:]


@dataclass
class Body:
    """One object at one frame, as the settling loop sees it.

    The world position of a point ``p`` of ``cloud`` is ``R @ p + t + [0, 0, dz]``, where
    ``dz`` is the correction found so far; ``cap`` is its settling cap delta_max (m).
    """

    label: str
    cloud: LocalCloud
    R: np.ndarray
    t: np.ndarray
    movable: bool
    cap: float
    dz: float = 0.0

    def z(self) -> np.ndarray:
        return self.cloud.points @ self.R[2] + self.t[2] + self.dz

    def world(self, idx: np.ndarray) -> np.ndarray:
        p = self.cloud.points[idx] @ self.R.T + self.t
        p[:, 2] += self.dz
        return p

    def world_bounds(self) -> np.ndarray:
        """(2, 3) world AABB (of the object-frame box's corners, so slightly loose)."""
        w = self.cloud.corners() @ self.R.T + self.t
        w[:, 2] += self.dz
        return np.stack([w.min(axis=0), w.max(axis=0)])


@dataclass
class Settled:
    """What settling one frame found for one body."""

    dz: float
    """total correction along +Z (m), all passes"""
    lower: float
    """smallest correction (m) that keeps penetration of the final support within eps"""
    support: str
    """'ground' or the label of the supporting object (last pass)"""
    gap: float
    """signed gap to the support before any correction (m); negative = penetration"""
    contact: bool
    """whether it ends within eps of its support (False: still floating, e.g. in flight)"""


def bottom_indices(z: np.ndarray, p_bot: float) -> np.ndarray:
    """Indices of the bottom set (eq. 11): the points at or below the ``p_bot`` quantile of height."""
    k = max(1, int(np.ceil(p_bot * len(z))))
    return np.argpartition(z, k - 1)[:k]


def correction(d_min: float, eps: float, cap: float) -> float:
    """Gravity-axis correction of eq. 12 for the lowest signed distance ``d_min`` (m)."""
    if d_min < -eps:  # penetration
        return -(d_min + eps)
    if d_min > eps:  # floating, settling capped at delta_max
        return -min(d_min - eps, cap)
    return 0.0


def support_gap(bottom: np.ndarray, body: Body, radius: float, min_normal_z: float) -> float:
    """Smallest vertical gap (m) from world points ``bottom`` (B, 3) to the upward surface of ``body`` (eq. 13).

    Eq. 13 takes the nearest surface point (KD-tree); inside a support that can be a side
    wall rather than the top the object must come out of, so here the KD-tree holds the
    body's upward-facing surface (normal z >= ``min_normal_z``) by its horizontal position,
    and each bottom point is measured vertically to the tangent plane of the surface points
    within ``spacing`` of it in plan: directly under it (a mug next to a plate is not on
    the plate), the highest where several are. Gaps count within ``radius`` (above or
    inside), and only when the bottom's centre is over the body too (the rim of an object
    standing beside a thin one is not carried by it; an object whose centre is not over a
    support would tip off it). ``inf`` when the body gives no support.
    """
    lo, hi = body.world_bounds()
    blo, bhi = bottom.min(axis=0), bottom.max(axis=0)
    r = radius
    if (blo[:2] > hi[:2] + r).any() or (bhi[:2] < lo[:2] - r).any() or blo[2] > hi[2] + r or bhi[2] < lo[2] - r:
        return np.inf
    tree, points, normals = body.cloud.upward(body.R, body.t, min_normal_z)
    if tree is None:
        return np.inf
    k = min(8, len(points))
    dist, nn = tree.query(bottom[:, :2], k=k, distance_upper_bound=body.cloud.spacing)
    dist, nn = dist.reshape(len(bottom), k), nn.reshape(len(bottom), k)
    found = np.isfinite(dist)
    nn = np.where(found, nn, 0)
    p, n = points[nn], normals[nn]  # (B, k, 3)
    # height of each neighbour's tangent plane at the bottom point's (x, y)
    h = p[..., 2] + body.dz - (n[..., 0] * (bottom[:, None, 0] - p[..., 0]) + n[..., 1] * (bottom[:, None, 1] - p[..., 1])) / n[..., 2]
    top = np.where(found, h, -np.inf).max(axis=1)
    gap = bottom[:, 2] - top  # +inf where nothing is under the point
    centre = np.argmin(np.linalg.norm(bottom[:, :2] - bottom[:, :2].mean(axis=0), axis=1))
    near = np.abs(gap) <= radius
    if not near[centre]:
        return np.inf
    return float(gap[near].min())


def settle_frame(bodies: list[Body], *, p_bot: float, eps: float, tau: float, n_asm: int, min_normal_z: float) -> list[Settled]:
    """Contact projection with inter-object support for one frame (eq. 11-13), ``n_asm`` passes.

    Bodies are processed from the lowest bottom up; each one is settled onto the ground
    or onto the closest upward surface of a body processed before it in the same pass.
    Supports are searched within ``tau`` (eq. 13) and, for a body floating higher than
    that, down to the ground, so a drop stops on the first surface below it instead of
    passing through a thin object. Bodies with ``movable=False`` act as supports only.
    Mutates ``body.dz``.
    """
    out: list[Settled | None] = [None] * len(bodies)
    first_gap = [np.nan] * len(bodies)
    for _ in range(n_asm):
        zs = [b.z() for b in bodies]
        bottoms = [bottom_indices(z, p_bot) for z in zs]
        heights = [float(z[idx].min()) for z, idx in zip(zs, bottoms)]
        settled: list[Body] = []
        for i in np.argsort(heights, kind="stable"):
            body = bodies[i]
            if body.movable:
                bottom = body.world(bottoms[i])
                d_min, support = float(bottom[:, 2].min()), "ground"
                radius = max(tau, d_min)
                for other in settled:
                    gap = support_gap(bottom, other, radius, min_normal_z)
                    if gap < d_min:
                        d_min, support = gap, other.label
                if np.isnan(first_gap[i]):
                    first_gap[i] = d_min
                before = body.dz
                step = correction(d_min, eps, body.cap)
                body.dz += step
                contact = d_min + step <= eps * (1 + 1e-9)
                out[i] = Settled(body.dz, before - (d_min + eps), support, first_gap[i], contact)
            settled.append(body)
    return out
