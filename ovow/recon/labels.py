"""Names for instances without a VLM: ``<colour>_<noun>`` from the object's pixels and points.

The paper's Qwen3-VL gives open-vocabulary labels; the CPU default reads what geometry can
tell reliably: the dominant colour (median RGB -> HSV bins) and a coarse shape class from
the back-projected points in a frame whose vertical is the support normal:

- ``ball``: the points fit a sphere;
- round footprint (a circle fits the outline of the points seen from above): ``plate`` if
  flat, ``bowl`` if low, ``bottle`` if tall and slim, otherwise ``can``;
- otherwise ``board`` if flat, else ``box``.

``pipeline`` appends the index, so labels read ``red_box_0``, ``blue_can_1``.
"""

from __future__ import annotations

import colorsys

import numpy as np

from ovow.recon.geometry import horizontal_basis

#: (upper hue bound in degrees, name); hue wraps round to red
_HUES = ((15, "red"), (40, "orange"), (70, "yellow"), (160, "green"), (200, "cyan"), (260, "blue"),
         (300, "purple"), (345, "pink"), (361, "red"))


def colour_name(colors: np.ndarray) -> str:
    """Basic colour word of (N, 3) uint8 RGB pixels (their per-channel median)."""
    if len(colors) == 0:
        return "grey"
    r, g, b = np.median(np.asarray(colors, np.float64), axis=0) / 255.0
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    if v < 0.2:
        return "black"
    if s < 0.22:
        return "white" if v > 0.75 else "grey"
    hue = h * 360.0
    name = next(n for bound, n in _HUES if hue < bound)
    if name in ("red", "orange", "yellow") and v < 0.55:
        return "brown"
    return name


def _basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows: two horizontal axes and ``up``."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    return np.vstack([horizontal_basis(up), up])


def _circle_residual(xy: np.ndarray) -> tuple[float, float]:
    """Relative RMS distance of the 2D outline of ``xy`` (N, 2) to its best circle, and the radius."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):
        return np.inf, 0.0
    # sample the outline evenly: hull vertices alone cluster at the corners of a box
    edges = np.roll(hull, -1, axis=0) - hull
    lengths = np.linalg.norm(edges, axis=1)
    step = lengths.sum() / 200.0
    pts = np.concatenate([hull[i] + np.outer(np.arange(0, lengths[i], step) / max(lengths[i], 1e-12), edges[i])
                          for i in range(len(hull))])
    A = np.column_stack([pts, np.ones(len(pts))])
    sol, *_ = np.linalg.lstsq(A, (pts**2).sum(axis=1), rcond=None)
    centre = sol[:2] / 2.0
    radius = float(np.sqrt(max(sol[2] + centre @ centre, 1e-12)))
    residual = np.abs(np.linalg.norm(pts - centre, axis=1) - radius)
    # trimmed: the straight chord closing a half-seen cylinder's outline is not evidence against it
    kept = np.sort(residual)[: int(0.6 * len(residual))]
    return float(np.sqrt(np.mean(kept**2)) / radius), radius


def _sphere_residual(points: np.ndarray) -> tuple[float, float]:
    """Relative median distance of (N, 3) points to their best sphere, and its radius."""
    A = np.column_stack([points, np.ones(len(points))])
    sol, *_ = np.linalg.lstsq(A, (points**2).sum(axis=1), rcond=None)
    centre = sol[:3] / 2.0
    radius = float(np.sqrt(max(sol[3] + centre @ centre, 1e-12)))
    return float(np.median(np.abs(np.linalg.norm(points - centre, axis=1) - radius)) / radius), radius


def shape_noun(points: np.ndarray, up: np.ndarray) -> tuple[str, np.ndarray]:
    """Coarse shape class of (N, 3) points (metres) with vertical ``up`` (3,); also the size (3,) in m.

    The size is (footprint long side, footprint short side, height), robust percentiles.
    """
    if len(points) < 10:
        return "object", np.zeros(3)
    local = (points - points.mean(axis=0)) @ _basis(up).T
    xy = local[:, :2]
    # principal axes of the footprint give a size independent of the object's yaw
    _, _, vt = np.linalg.svd(xy - xy.mean(axis=0), full_matrices=False)
    along = xy @ vt.T
    lo, hi = np.percentile(along, [2, 98], axis=0)
    z_lo, z_hi = np.percentile(local[:, 2], [2, 98])
    size = np.array([hi[0] - lo[0], hi[1] - lo[1], z_hi - z_lo])
    sphere_res, sphere_r = _sphere_residual(points)
    if sphere_res < 0.03 and 1.2 * sphere_r < size[2] < 2.4 * sphere_r and max(size) < 2.4 * sphere_r:
        return "ball", size
    circle_res, radius = _circle_residual(xy)
    width = max(size[0], 1e-6)
    flat = size[2] < 0.15 * width
    if circle_res < 0.03:
        diameter = 2.0 * radius
        if flat:
            return "plate", size
        if size[2] < 0.6 * diameter:
            return "bowl", size
        return ("bottle" if size[2] > 2.5 * diameter else "can"), size
    return ("board" if flat else "box"), size


def describe(colors: np.ndarray, points: np.ndarray, up: np.ndarray) -> tuple[str, str]:
    """Default labeller: ``(noun, description)``, e.g. ``("red_box", "red box, about 12 x 8 x 5 cm")``.

    Parameters
    ----------
    colors : (N, 3) uint8 RGB of the object's pixels
    points : (N, 3) float, metres, the object's back-projected points (any frame)
    up : (3,) float, the vertical (support normal) in the frame of ``points``
    """
    colour = colour_name(colors)
    noun, size = shape_noun(np.asarray(points, np.float64), np.asarray(up, np.float64))
    cm = " x ".join(f"{x * 100:.0f}" for x in size)
    return f"{colour}_{noun}", f"{colour} {noun}, about {cm} cm (footprint x height, visible part)"
