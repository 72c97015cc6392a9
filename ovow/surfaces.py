"""Surface geometry of one triangle mesh, shared by the reconstruction and the bench: samples that
follow a deforming mesh, exact point-to-surface distances (Open3D ``RaycastingScene``) and the
mesh's rotational symmetries.

It sits outside both packages because both ask it: the pipeline skips the spin of a rotationally
symmetric mover when it re-tracks one (:mod:`ovow.recon.pipeline`), the pose metrics leave such
objects out (:mod:`ovow.bench.metrics`), and the Chamfer distance measures samples to surfaces.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ovow.errors import require


def raycasting_scene(triangles: Iterable[tuple[np.ndarray, np.ndarray]], feature: str = "ray-cast rendering"):
    """``(open3d, RaycastingScene)`` holding the given triangle meshes; mesh ``i`` gets geometry id ``i``.

    Parameters
    ----------
    triangles : ``(vertices, faces)`` pairs: (V, 3) metres, in the frame the rays (or queries) use, and (F, 3) indices
    feature : what needs Open3D, for the error raised when it is not installed
    """
    o3d = require("open3d", feature)
    scene = o3d.t.geometry.RaycastingScene()
    for vertices, faces in triangles:
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
        )
    return o3d, scene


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


def nearest_surface_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) distance (m) from points (N, 3) to the surface of the mesh (vertices (V, 3), faces (F, 3))."""
    import open3d as o3d

    _, scene = raycasting_scene([(vertices, faces)], "surface distances")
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
