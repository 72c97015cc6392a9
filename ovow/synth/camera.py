"""The synthetic camera: a pinhole matching MuJoCo's, static or orbiting on an arc, looking down at the objects."""

from __future__ import annotations

import numpy as np

from ovow.scene import Camera
from ovow.synth.toy import look_at


def intrinsics(size: int, fov_deg: float) -> np.ndarray:
    """(3, 3) K of MuJoCo's camera for a ``size`` x ``size`` image with vertical field of view ``fov_deg``.

    MuJoCo's frustum spans the image edges, so ``f = (H / 2) / tan(fovy / 2)`` with square
    pixels, and the optical axis passes through the image centre, which is pixel
    ``(W - 1) / 2`` when pixel centres sit at integer coordinates (the OpenCV convention).
    """
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    c = (size - 1) / 2
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def occluding_azimuth(positions: np.ndarray, heights: np.ndarray, radii: np.ndarray, elevation: float,
                      rng: np.random.Generator) -> float:
    """Azimuth (rad) looking across the pair of objects where the front one hides most of the one behind.

    Seen from elevation ``el``, an object of height h hides the ground up to ``h / tan(el)``
    behind it; the pair whose gap is shortest relative to that reach is chosen, the taller
    in front.

    positions : (N, 2) ground positions, metres; heights, radii : (N,) heights and footprint radii, metres
    """
    if len(positions) < 2:
        return float(rng.uniform(0, 2 * np.pi))
    gap = np.linalg.norm(positions[:, None] - positions[None], axis=-1) - radii[:, None] - radii[None]
    reach = np.maximum(heights[:, None], heights[None]) / np.tan(np.radians(elevation))
    score = reach - gap
    np.fill_diagonal(score, -np.inf)
    i, j = np.unravel_index(np.argmax(score), score.shape)
    front, back = (i, j) if heights[i] >= heights[j] else (j, i)
    u = positions[front] - positions[back]
    return float(np.arctan2(u[1], u[0]) + rng.uniform(-0.15, 0.15))


def orbit(points: np.ndarray, *, n_frames: int, size: int, fov: float, elevation: float, azimuth: float,
          arc_degrees: float, distance: float | None) -> Camera:
    """A camera looking at the centre of ``points`` (N, 3) world, metres, static (``arc_degrees`` 0) or on an arc.

    With ``distance`` None the camera backs off until the bounding sphere of ``points``
    fills 90 % of the field of view.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    if distance is None:
        distance = radius / np.sin(0.45 * np.radians(fov))
    u = np.linspace(-0.5, 0.5, n_frames) if n_frames > 1 else np.zeros(1)
    az = azimuth + np.radians(arc_degrees) * u
    el = np.radians(elevation)
    eyes = centre + distance * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], axis=1)
    world_to_camera = np.stack([look_at(eye, centre) for eye in eyes])
    K = np.broadcast_to(intrinsics(size, fov), (n_frames, 3, 3))
    return Camera(K, world_to_camera, size, size)
