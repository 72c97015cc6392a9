"""Per-object geometry comparisons: volumetric IoU, Chamfer-L2 / F-score, rotational symmetries.

Meshes are compared in their object frames, moved by 4 x 4 poses into one common frame
(the camera frame of frame 0, see :mod:`ovow.bench.metrics`). Inside/outside tests use
Open3D's ``RaycastingScene.compute_occupancy`` (ray parity, fast), surface distances its
``compute_distance``, nearest neighbours SciPy's ``cKDTree``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    from ovow.recon.geometry import raycasting_scene

    return raycasting_scene([(vertices, faces)], "volumetric metrics (ovow.bench)")[1]


def _occupancy(scene, points: np.ndarray, rays: int = 1) -> np.ndarray:
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, bool)
    occ = scene.compute_occupancy(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)), nsamples=rays)
    return occ.numpy().astype(bool)


@dataclass(frozen=True, eq=False)
class Solid:
    """A mesh prepared for volume tests: samples inside it, its volume and ray-casting scene.

    Build with :meth:`build` from ``vertices`` (V, 3) float (object frame, metres) and
    ``faces`` (F, 3) int.
    """

    vertices: np.ndarray
    faces: np.ndarray
    volume: float
    inside: np.ndarray  # (N, 3) stratified samples inside the mesh, object frame
    scene: object
    rays: int  # rays per inside test: 1 for a closed mesh, 3 (majority vote) to tolerate holes

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which points (N, 3), object frame, are inside."""
        return _occupancy(self.scene, points, self.rays)

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, n_inside: int = 4000, seed: int = 0) -> Solid:
        """About ``n_inside`` stratified samples (one uniform point per cell of a lattice over
        the bounding box, kept where inside); unlike cell centres they do not alias with box faces."""
        from ovow.scene import edges_watertight

        vertices = np.asarray(vertices, np.float64)
        scene = _raycasting_scene(vertices, faces)
        rays = 1 if edges_watertight(np.asarray(faces)) else 3
        tri = vertices[faces]
        volume = abs(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        box_volume = float(np.prod(np.maximum(hi - lo, 1e-9)))
        # lattice spacing so that about n_inside cells fall inside the solid
        fill = max(volume / box_volume, 1e-3)
        h = (box_volume / (n_inside / fill)) ** (1.0 / 3.0)
        axes = [lo[a] + h * (np.arange(max(int(np.ceil((hi[a] - lo[a]) / h)), 1)) + 0.5) for a in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        grid += np.random.default_rng(seed).uniform(-0.5 * h, 0.5 * h, grid.shape)
        inside = grid[_occupancy(scene, grid, rays)]
        return cls(vertices, np.asarray(faces), volume, inside, scene, rays)


def solid_iou(a: Solid, pose_a: np.ndarray, b: Solid, pose_b: np.ndarray) -> float:
    """Volumetric IoU of two solids placed by object-to-common-frame poses (4, 4).

    The intersection volume is estimated from both sides, ``|A n B| ~ V_A f_AB`` where
    ``f_AB`` is the fraction of A's inside samples that fall inside B (and symmetrically),
    and the two estimates are averaged; the volumes themselves are exact (divergence
    theorem). Identical solids give exactly 1.0. Stratified sampling makes each fraction
    unbiased with a standard error below the Monte-Carlo one, ``sqrt(f (1 - f) / n)``:
    at the default 4000 samples per solid, at most 0.008 per fraction, and an IoU error
    below 0.01 on the known-answer tests (nested, shifted and disjoint solids).
    """
    if a.volume <= 0 or b.volume <= 0 or len(a.inside) == 0 or len(b.inside) == 0:
        return 0.0
    a_to_b = np.linalg.inv(pose_b) @ pose_a
    b_to_a = np.linalg.inv(pose_a) @ pose_b
    pa = a.inside @ a_to_b[:3, :3].T + a_to_b[:3, 3]
    pb = b.inside @ b_to_a[:3, :3].T + b_to_a[:3, 3]
    f_ab = float(b.contains(pa).mean())
    f_ba = float(a.contains(pb).mean())
    inter = 0.5 * (a.volume * f_ab + b.volume * f_ba)
    union = a.volume + b.volume - inter
    return float(np.clip(inter / union, 0.0, 1.0)) if union > 0 else 0.0


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points on a mesh surface kept as (face, barycentric) so they follow a deforming mesh."""

    faces: np.ndarray  # (N, 3) vertex indices of the triangle each sample lies on
    bary: np.ndarray  # (N, 3) barycentric weights

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, n: int = 2000, seed: int = 0) -> SurfaceSamples:
        """Area-uniform samples: same mesh and seed give the same samples."""
        tri = np.asarray(vertices, np.float64)[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(seed)
        face = rng.choice(len(faces), size=n, p=area / area.sum()) if area.sum() > 0 else rng.integers(0, len(faces), n)
        r = rng.random((n, 2))
        flip = r.sum(axis=1) > 1  # fold the unit square onto the triangle
        r[flip] = 1 - r[flip]
        bary = np.column_stack([1 - r.sum(axis=1), r])
        return cls(np.asarray(faces)[face], bary)

    def points(self, vertices: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) sample positions for these vertices (V, 3), moved by ``pose`` (4, 4) if given."""
        p = np.einsum("nk,nkd->nd", self.bary, np.asarray(vertices, np.float64)[self.faces])
        if pose is not None:
            p = p @ pose[:3, :3].T + pose[:3, 3]
        return p


def chamfer_fscore(
    pred: tuple[np.ndarray, np.ndarray, np.ndarray],
    gt: tuple[np.ndarray, np.ndarray, np.ndarray],
    thresholds: tuple[float, ...] = (0.01, 0.02, 0.05),
) -> tuple[float, list[float]]:
    """Chamfer-L2 (m^2) and F-scores between two surfaces.

    Parameters
    ----------
    pred, gt : ``(samples (N, 3), vertices (V, 3), faces (F, 3))`` of the predicted and ground-truth
        surfaces, metres: points sampled on each mesh, and the mesh
    thresholds : distances tau (m) of the F-scores

    Chamfer-L2 is ``0.5 * (mean_p d(p, G)^2 + mean_g d(g, P)^2)`` (the squared form of Mescheder
    et al. 2019), with each side's samples measured to the other side's *surface* (exact, not to its
    samples): two samplings of one surface lie apart by about half their spacing, which would
    score a perfect reconstruction 0.07 cm^2 (2.7 mm RMS) at 2000 samples on suite 4d's objects.
    F-score at tau is the harmonic mean of precision (fraction of pred samples within tau of the
    true surface) and recall (the converse).
    """
    d_pg = nearest_surface_distance(gt[1], gt[2], pred[0])
    d_gp = nearest_surface_distance(pred[1], pred[2], gt[0])
    chamfer = 0.5 * (float(np.mean(d_pg**2)) + float(np.mean(d_gp**2)))
    scores = []
    for tau in thresholds:
        precision = float(np.mean(d_pg <= tau))
        recall = float(np.mean(d_gp <= tau))
        scores.append(0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall))
    return chamfer, scores


def nearest_surface_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) distance (m) from points (N, 3) to the surface of the mesh (vertices (V, 3), faces (F, 3))."""
    import open3d as o3d

    scene = _raycasting_scene(vertices, faces)
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy().astype(np.float64)


def symmetry_axis(vertices: np.ndarray, faces: np.ndarray, *, tol: float = 0.01, n: int = 1000,
                  moment_tol: float = 0.02) -> np.ndarray | None:
    """Axis (3,) (object frame) of a continuous rotational symmetry of the mesh, or None.

    Candidates are the principal axes of inertia whose other two moments are equal within
    ``moment_tol`` (2 %; all three for a sphere); a candidate is accepted when rotating surface samples
    about it (through the centroid) by two generic angles moves none of them (95th
    percentile) farther than ``tol`` x the bounding-box diagonal from the surface.
    Rotation errors are meaningless about such an axis, so the pose metrics skip these
    objects.
    """
    import trimesh
    from scipy.spatial.transform import Rotation

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    moments = np.asarray(mesh.principal_inertia_components, np.float64)
    axes = np.asarray(mesh.principal_inertia_vectors, np.float64)
    scale = max(float(np.abs(moments).max()), 1e-18)
    candidates = [
        axes[k] for k in range(3) if abs(moments[(k + 1) % 3] - moments[(k + 2) % 3]) <= moment_tol * scale
    ]
    if not candidates:
        return None
    center = np.asarray(mesh.center_mass if mesh.is_volume else mesh.centroid, np.float64)
    samples = SurfaceSamples.build(vertices, faces, n=n, seed=1).points(vertices) - center
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    for axis in candidates:
        worst = 0.0
        for angle in (0.9, 2.3):  # generic angles: no small polygon count is invariant under both
            rotated = Rotation.from_rotvec(axis * angle).apply(samples) + center
            worst = max(worst, float(np.percentile(nearest_surface_distance(vertices, faces, rotated), 95)))
        if worst <= tol * diag:
            return axis / np.linalg.norm(axis)
    return None


def symmetry_rotations(vertices: np.ndarray, faces: np.ndarray, *, tol: float = 0.01, n: int = 1000) -> np.ndarray:
    """(k, 3, 3) rotations (object frame, about the centroid) that map the mesh onto itself, identity first.

    The discrete symmetries a pose metric must not count as error: a box turned by a half turn
    about any of its axes looks the same (BOP's symmetry-aware pose errors do the same). The
    candidates are the 24 rotations that take the principal axes of inertia onto themselves
    (up to sign); where two moments are equal those axes are arbitrary, so the oriented
    bounding box's axes are used instead (a square prism's quarter turns). A candidate is kept
    under the test of :func:`symmetry_axis`. Continuous symmetries are that function's job.
    """
    import itertools

    import trimesh
    from scipy.spatial.transform import Rotation

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    moments = np.sort(np.asarray(mesh.principal_inertia_components, np.float64))
    scale = max(float(np.abs(moments).max()), 1e-18)
    if np.diff(moments).min() <= 0.02 * scale:
        axes = np.asarray(mesh.bounding_box_oriented.primitive.transform, np.float64)[:3, :3].T
    else:
        axes = np.asarray(mesh.principal_inertia_vectors, np.float64)
    center = np.asarray(mesh.center_mass if mesh.is_volume else mesh.centroid, np.float64)
    samples = SurfaceSamples.build(vertices, faces, n=n, seed=1).points(vertices) - center
    limit = tol * float(np.linalg.norm(np.ptp(vertices, axis=0)))
    found = [np.eye(3)]
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            P[list(perm), range(3)] = signs  # principal axis k goes to signs[k] * axis perm[k]
            if np.linalg.det(P) < 0 or np.allclose(P, np.eye(3)):
                continue
            R = axes.T @ P @ axes  # in the object frame (rows of ``axes`` are the principal axes)
            moved = Rotation.from_matrix(R).apply(samples) + center
            if np.percentile(nearest_surface_distance(vertices, faces, moved), 95) <= limit:
                found.append(R)
    return np.stack(found)
