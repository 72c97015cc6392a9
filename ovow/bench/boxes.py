"""Scene-IoU: volumetric IoU of the unions of per-object boxes (paper sec. 4.2, "Scene-IoU").

A box is ``(center (3,), axes (3, 3), half (3,))``: ``axes`` holds the box axes as
columns, so a point ``x`` is inside when ``|axes.T @ (x - center)| <= half`` on every axis.
Both scenes are first mapped into the camera frame of frame 0 (see
:func:`ovow.bench.metrics.in_camera0`), so the boxes of the two scenes live in one frame.

- **AABB** boxes are axis-aligned in a *gravity frame*: camera-0 coordinates rotated so
  that +Z is the ground-truth ground normal (:func:`gravity_frame`). The IoU of two unions
  of axis-aligned boxes is computed **exactly** (:func:`aabb_union_iou`).
- **OBB** boxes are the minimum-volume oriented boxes of each object's mesh
  (:func:`oriented_box`: exact up to 64 hull vertices, a seeded subset beyond). Their union
  IoU is estimated by Monte-Carlo sampling (:func:`box_union_iou`), see there for the
  error bound.
"""

from __future__ import annotations

import numpy as np

#: a box: (center (3,), axes (3, 3) columns, half extents (3,)), metres
Box = tuple[np.ndarray, np.ndarray, np.ndarray]


def gravity_frame(up: np.ndarray, forward: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rotation from camera-0 coordinates to a gravity-aligned frame.

    Parameters
    ----------
    up : (3,) the ground normal in camera-0 coordinates (pointing away from the floor)
    forward : (3,) a direction that fixes the heading (default: the optical axis +Z);
        its projection on the ground becomes +X, so the frame is unique

    Returns
    -------
    R : (3, 3) with rows (x, y, z=up), so ``p_gravity = R @ p_camera0``
    """
    z = np.asarray(up, np.float64) / np.linalg.norm(up)
    forward = np.array([0.0, 0.0, 1.0]) if forward is None else np.asarray(forward, np.float64)
    x = forward - z * (z @ forward)
    if np.linalg.norm(x) < 1e-6:  # camera looks straight down: take the camera's +X as heading
        x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def aabb_of_points(points: np.ndarray) -> np.ndarray:
    """(2, 3) min and max corner of points (N, 3)."""
    return np.stack([points.min(axis=0), points.max(axis=0)])


def aabb_union_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> float:
    """Exact volumetric IoU of the union of axis-aligned boxes ``boxes_a`` and that of ``boxes_b``.

    Parameters
    ----------
    boxes_a, boxes_b : (n, 2, 3) and (m, 2, 3) float, min and max corners, metres

    Coordinate compression: the box faces cut space into a grid of cells, each of which
    is entirely inside or outside every box, so summing cell volumes is exact.
    Returns 0.0 when one side has no box, NaN when neither has volume.
    """
    boxes_a = np.asarray(boxes_a, np.float64).reshape(-1, 2, 3)
    boxes_b = np.asarray(boxes_b, np.float64).reshape(-1, 2, 3)
    if len(boxes_a) == 0 or len(boxes_b) == 0:
        return float("nan") if len(boxes_a) == len(boxes_b) else 0.0
    boxes = np.concatenate([boxes_a, boxes_b])
    widths, inside = [], []
    for axis in range(3):
        cuts = np.unique(boxes[:, :, axis])
        mids = 0.5 * (cuts[1:] + cuts[:-1])
        widths.append(np.diff(cuts))
        # (boxes, cells on this axis): the cell's span lies within the box's span
        inside.append((mids[None] > boxes[:, 0, axis, None]) & (mids[None] < boxes[:, 1, axis, None]))
    cell_in = inside[0][:, :, None, None] & inside[1][:, None, :, None] & inside[2][:, None, None, :]
    volume = widths[0][:, None, None] * widths[1][None, :, None] * widths[2][None, None, :]
    in_a = cell_in[: len(boxes_a)].any(axis=0)
    in_b = cell_in[len(boxes_a) :].any(axis=0)
    union = float(volume[in_a | in_b].sum())
    if union <= 0:
        return float("nan")
    return float(volume[in_a & in_b].sum()) / union


def aabb_as_box(aabb: np.ndarray) -> Box:
    """An axis-aligned (2, 3) box as ``(center, axes=I, half)``."""
    aabb = np.asarray(aabb, np.float64)
    return 0.5 * (aabb[0] + aabb[1]), np.eye(3), 0.5 * (aabb[1] - aabb[0])


def oriented_box(points: np.ndarray, *, max_points: int = 64, seed: int = 0) -> Box:
    """Minimum-volume oriented box of points (N, 3).

    The orientation comes from trimesh's exact hull-based search on at most
    ``max_points`` hull vertices (a seeded subset when the hull has more: the search
    costs about a second for a 600-vertex hull); the centre and extents are then fitted
    to *all* points in that orientation, so the box always contains them. Exact for
    hulls of up to ``max_points`` vertices (boxes, most household shapes).
    """
    import trimesh
    from scipy.spatial import ConvexHull

    points = np.asarray(points, np.float64)
    hull = points[ConvexHull(points).vertices]
    if len(hull) > max_points:
        hull = hull[np.random.default_rng(seed).choice(len(hull), max_points, replace=False)]
    to_origin, _ = trimesh.bounds.oriented_bounds(hull)
    axes = np.linalg.inv(to_origin)[:3, :3]
    local = points @ axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    return axes @ (0.5 * (lo + hi)), axes, 0.5 * (hi - lo)


def transform_box(box: Box, T: np.ndarray) -> Box:
    """The box moved by a rigid transform T (4, 4)."""
    center, axes, half = box
    return T[:3, :3] @ center + T[:3, 3], T[:3, :3] @ axes, half


def _contains(boxes: list[Box], points: np.ndarray) -> np.ndarray:
    """(len(boxes), N) bool: which boxes contain each point (N, 3); faces count as inside."""
    out = np.empty((len(boxes), len(points)), bool)
    for k, (center, axes, half) in enumerate(boxes):
        local = (points - center) @ axes
        out[k] = (np.abs(local) <= half * (1 + 1e-9) + 1e-12).all(axis=1)
    return out


def box_union_iou(boxes_a: list[Box], boxes_b: list[Box], *, n_samples: int = 50_000, seed: int = 0) -> float:
    """Volumetric IoU of two unions of oriented boxes, by Monte-Carlo sampling.

    Samples are drawn from the boxes of both sides (box k with probability proportional to
    its volume, uniformly inside it) and weighted by ``1 / c(x)``, ``c(x)`` being the number
    of boxes (of both sides) that contain the sample; the weighted samples are then
    uniform over the union ``A u B``, and the IoU is the weighted fraction inside ``A n B``.

    Error bound: the estimate is a ratio of weighted binomial counts whose standard error
    is at most ``0.5 * sqrt(c_max / n_samples)`` (``c_max``: the largest number of boxes
    overlapping at one point, 2 when only each prediction overlaps its ground truth):
    with the default 50 000 samples, 0.0032 for ``c_max = 2``, and a 3-sigma bound of
    0.01. Identical unions give exactly 1.0 and disjoint ones exactly 0.0. Deterministic
    for a fixed ``seed``.
    """
    if not boxes_a or not boxes_b:
        return float("nan") if len(boxes_a) == len(boxes_b) else 0.0
    boxes = list(boxes_a) + list(boxes_b)
    volumes = np.array([8.0 * np.prod(half) for _, _, half in boxes])
    if volumes.sum() <= 0:
        return float("nan")
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(n_samples, volumes / volumes.sum())
    parts = []
    for (center, axes, half), n in zip(boxes, counts):
        u = rng.uniform(-1.0, 1.0, (n, 3)) * half
        parts.append(center + u @ axes.T)
    points = np.concatenate(parts)
    inside = _contains(boxes, points)
    weight = 1.0 / inside.sum(axis=0)  # >= 1 box always holds its own sample
    in_a = inside[: len(boxes_a)].any(axis=0)
    in_b = inside[len(boxes_a) :].any(axis=0)
    return float(weight[in_a & in_b].sum() / weight.sum())
