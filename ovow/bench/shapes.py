"""Per-object geometry comparisons: volumetric IoU, Chamfer-L2 / F-score, rotational symmetries.

Meshes are compared in their object frames, moved by 4 x 4 poses into one common frame
(the camera frame of frame 0, see :mod:`ovow.bench.metrics`). Inside/outside tests use
Open3D's ``RaycastingScene.compute_occupancy`` (ray parity, fast), surface distances its
``compute_distance``, nearest neighbours SciPy's ``cKDTree``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.surfaces import nearest_surface_distance, raycasting_scene


def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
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
