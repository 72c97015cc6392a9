"""Contact projection (paper eq. 11-12) and inter-object support (eq. 13) in a gravity-aligned world.

The world here is already aligned (ground z = 0, +Z up), so the signed distance to the
ground of a point is its z. Corrections move objects along the gravity axis only, after
objects standing on the ground are laid flat on their nearest resting face
(:func:`level_on_ground`, an extension).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ovow.errors import require
from ovow.scene import Mesh, Scene, rotation_angle_deg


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
    room: float = 0.0
    """how far (m) it could be lowered from where it was found (first pass) before coming within eps of
    anything under it: its support, or any surface under any of its points on a drop to the ground"""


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
    the plate), the highest where several are, and never above the highest of those points. Gaps count within ``radius`` (above or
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
    # no higher than the highest neighbour: a steep facet's plane (normal z down to min_normal_z)
    # carried a spacing sideways rises above the surface it belongs to (by up to 1.7 spacings at
    # 60 deg; 8 mm under a can on a board sampled 13 mm apart), and the object would float over it
    h = np.minimum(h, np.where(found, p[..., 2], -np.inf).max(axis=1, keepdims=True) + body.dz)
    top = np.where(found, h, -np.inf).max(axis=1)
    gap = bottom[:, 2] - top  # +inf where nothing is under the point
    centre = np.argmin(np.linalg.norm(bottom[:, :2] - bottom[:, :2].mean(axis=0), axis=1))
    near = np.abs(gap) <= radius
    if not near[centre]:
        return np.inf
    return float(gap[near].min())


#: share of an object's points that must be over another's upward surface for that surface to stop its drop
DROP_STOP_MIN_SHARE = 0.1


def clearance_below(points: np.ndarray, body: Body, min_normal_z: float, min_share: float = DROP_STOP_MIN_SHARE) -> float:
    """Smallest vertical gap (m) from any of the world ``points`` (P, 3) down to the upward surface of ``body``.

    Unlike :func:`support_gap` there is no centre rule and no bottom set: this bounds how far
    an object may be lowered without passing into ``body`` (a slab bent over a block has its
    lowest points, and their centre, beside the block). Points more than the cloud spacing
    below ``body``'s surface are beside or under it, not above, and do not count; ``inf``
    when fewer than ``min_share`` of the points are over ``body``.
    """
    lo, hi = body.world_bounds()
    if (points[:, :2].min(axis=0) > hi[:2]).any() or (points[:, :2].max(axis=0) < lo[:2]).any():
        return np.inf
    tree, top, normals = body.cloud.upward(body.R, body.t, min_normal_z)
    if tree is None:
        return np.inf
    dist, nn = tree.query(points[:, :2], distance_upper_bound=body.cloud.spacing)
    found = np.isfinite(dist)
    if not found.any():
        return np.inf
    p, q, n = points[found], top[nn[found]], normals[nn[found]]
    # height of the nearest upward point's tangent plane under each point, as in support_gap
    h = q[:, 2] + body.dz - (n[:, 0] * (p[:, 0] - q[:, 0]) + n[:, 1] * (p[:, 1] - q[:, 1])) / n[:, 2]
    gap = p[:, 2] - h
    above = gap >= -body.cloud.spacing
    if above.sum() < min_share * len(points):
        return np.inf  # a corner over a neighbour's edge holds nothing up: it tips off (touching objects)
    return float(gap[above].min())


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
    room = [np.nan] * len(bodies)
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
                free = d_min - eps
                if free > 0 and support == "ground" and settled:
                    # a drop to the ground stops at any surface under the object, not only under its bottom set
                    every = body.world(np.arange(len(body.cloud.points)))
                    free = min(free, min(clearance_below(every, other, min_normal_z) for other in settled) - eps)
                if np.isnan(first_gap[i]):
                    first_gap[i], room[i] = d_min, free
                before = body.dz
                step = correction(d_min, eps, body.cap)
                if step < 0:
                    step = max(step, -max(0.0, free))
                body.dz += step
                contact = d_min + step <= eps * (1 + 1e-9)
                out[i] = Settled(body.dz, before - (d_min + eps), support, first_gap[i], contact, room[i])
            settled.append(body)
    return out


def resting_normals(mesh: Mesh, com: np.ndarray, min_face: float = 0.0) -> np.ndarray:
    """(K, 3) outward unit normals (object frame) of the convex hull faces the object can rest on.

    A rigid body lies still on a plane only on a face of its convex hull whose polygon holds
    the vertical projection of its centre of mass ``com`` (3,) (object frame, metres); on any
    other face it tips. Coplanar hull triangles form one face; faces smaller than
    ``min_face`` of the hull's area are left out (the facets of a tessellated curve, which
    a curved object rolls over rather than stands on).
    """
    return resting_faces(mesh, com, min_face)[0]


def resting_faces(mesh: Mesh, com: np.ndarray, min_face: float = 0.0, hold_tilt_deg: float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`resting_normals` (K, 3), and (K,) bool: whether each face holds the projection by at least the
    centre's height over it times ``tan(hold_tilt_deg)``. One that holds it by less is a knife edge, such
    as the strip of hull between a dumbbell's two rims, which the simulator's collision hulls (CoACD's, not
    this hull) do not reproduce: the body rolls off it."""
    trimesh = require("trimesh", "resting orientations")
    hull = trimesh.convex.convex_hull(np.asarray(mesh.vertices, np.float64))
    tri = hull.triangles
    n = hull.face_normals
    # the centre of mass projected on each triangle's plane, then a barycentric inside test
    p = com - np.einsum("fi,fi->f", com - tri[:, 0], n)[:, None] * n
    with np.errstate(divide="ignore", invalid="ignore"):  # a sliver triangle gives NaN: not inside
        inside = (trimesh.triangles.points_to_barycentric(tri, p) >= -1e-9).all(axis=1)
    group = np.arange(len(n))  # each triangle its own face, unless part of a coplanar facet
    area = hull.area_faces.copy()
    for k, faces in enumerate(hull.facets):
        group[faces] = len(n) + k
        area[faces] = hull.facets_area[k]
    keep = inside & (area >= min_face * hull.area)
    _, first = np.unique(group[keep], return_index=True)
    faces = np.flatnonzero(keep)[first]
    firm = np.array([hold_tilt_deg <= 0 or _holds(hull, np.flatnonzero(group == group[f]), com, hold_tilt_deg)
                     for f in faces], bool)
    return n[faces], firm


def _holds(hull, triangles: np.ndarray, com: np.ndarray, tilt_deg: float) -> bool:
    """Whether the face made of hull ``triangles`` holds the projection of ``com`` at least its height over
    the face times ``tan(tilt_deg)`` inside its polygon."""
    from ovow.physics.foot import _inside
    from ovow.recon.geometry import horizontal_basis

    normal = hull.face_normals[triangles[0]]
    corners = hull.vertices[np.unique(hull.faces[triangles])]
    height = float((com - corners[0]) @ -normal)
    flat = (corners - com) @ horizontal_basis(normal).T  # in the face's plane, the centre of mass at the origin
    return _inside(flat, np.zeros(2), height * np.tan(np.radians(tilt_deg)))


def level_rotation(R: np.ndarray, normals: np.ndarray, max_tilt_deg: float, min_tilt_deg: float = 0.0,
                   firm: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) world rotation that lays the resting face nearest to the floor flat, or the identity.

    ``R`` (3, 3) is the object's orientation; ``normals`` (K, 3) its resting faces' normals
    (object frame, :func:`resting_normals`). The face whose normal is closest to straight
    down is turned flat when it is within ``max_tilt_deg`` of it (a small tracking or
    fitting error); farther than that the object is leaning on something, and is left alone,
    and so it is when the face is within ``min_tilt_deg`` of flat already, or not ``firm`` (K,) bool
    (:func:`resting_faces`: a knife edge; the foot of :mod:`ovow.physics.foot` holds such an object where it is).
    """
    if not len(normals):
        return np.eye(3)
    world = normals @ R.T
    k = int(np.argmin(world[:, 2]))
    if firm is not None and not firm[k]:
        return np.eye(3)
    n = world[k]
    cos = float(np.clip(-n[2], -1.0, 1.0))
    if not min_tilt_deg < np.degrees(np.arccos(cos)) <= max_tilt_deg:
        return np.eye(3)
    axis = np.cross(n, [0.0, 0.0, -1.0])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / s * np.arctan2(s, cos)).as_matrix()


def level_on_ground(
    scene: Scene, max_tilt_deg: float, reach: float, min_face: float, min_tilt_deg: float = 0.0,
    hold_tilt_deg: float = 0.0,
) -> tuple[Scene, dict[str, float]]:
    """Rigid and static objects standing on the ground turned to lie flat on their nearest resting face.

    Contact projection (eq. 12) moves objects along gravity only, so an object whose pose is
    tilted by a few degrees (tracking drift, a fit to a partial view) ends on the ground on
    one edge, and a simulator tips it over onto a face. Here, at every frame where the
    object's lowest hull point is within ``reach`` (m) of the ground (the world is aligned:
    ground z = 0), it is turned about its centre of mass by the rotation of
    :func:`level_rotation` (tilts between ``min_tilt_deg`` and ``max_tilt_deg``) onto its
    resting faces of at least ``min_face`` of its hull's area, unless the face nearest is a knife
    edge (it holds the centre of mass through a tilt of less than ``hold_tilt_deg``: :func:`resting_faces`);
    the height is left to contact projection. Objects on other
    objects are left as they are (their support need not be level). Deformables are skipped.

    Returns the new scene and ``{label: largest correction (deg)}`` for the objects turned.
    """
    from ovow.export.inertia import mass_properties
    from ovow.scene import Motion

    instances, turned = [], {}
    for inst in scene.instances:
        if inst.motion == Motion.DEFORMABLE:
            instances.append(inst)
            continue
        com = mass_properties(inst).com
        normals, firm = resting_faces(inst.mesh, com, min_face, hold_tilt_deg)
        vertices = np.asarray(inst.mesh.vertices, np.float64)
        poses = inst.poses.copy()
        frames = [0] if inst.motion == Motion.STATIC else range(len(poses))  # a static object has one pose
        largest = 0.0
        for t in frames:
            R, p = poses[t, :3, :3], poses[t, :3, 3]
            if float((vertices @ R[2]).min() + p[2]) > reach:  # the lowest point (a hull vertex) off the ground
                continue
            Q = level_rotation(R, normals, max_tilt_deg, min_tilt_deg, firm)
            c = R @ com + p
            poses[t, :3, :3] = Q @ R
            poses[t, :3, 3] = Q @ (p - c) + c
            largest = max(largest, float(rotation_angle_deg(Q)))
        if inst.motion == Motion.STATIC:
            poses[:] = poses[0]
        if largest > 0:
            turned[inst.label] = largest
            inst = dataclasses.replace(inst, poses=poses)
        instances.append(inst)
    return scene.with_instances(instances), turned
