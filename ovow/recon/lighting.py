"""Stage 7 (paper section 3.4, "Environment Lighting Recovery", classical default).

The paper recovers an HDR map with an intrinsic-decomposition model. The default here is
simple and documented: every background pixel looks along a world direction; its colour
(sRGB, converted to linear) is what the scene sends back from that direction. So:

1. rays of the background pixels of up to ``max_frames`` frames, in world, are binned on an
   equirectangular map (longitude along the width, the world +Z pole at row 0: the layout of
   :class:`ovow.Lighting`), and colours are averaged per bin;
2. directions no frame saw are filled: those above the horizon of ``up`` with the mean seen
   radiance above it (the room / sky), those below with the mean seen below it (the floor);
   if a hemisphere was never seen, with the mean of everything seen;
3. ``ambient`` is the solid-angle weighted mean radiance of the map, and ``sun_direction``
   points at the brightest (lightly blurred) seen region.

A camera sees a small part of the sphere, so the map is mostly filled; it is a plausible
light, not a measurement. :func:`rotate_lighting` resamples it when the world is rotated
(physics assembly turns the world so the ground is z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.errors import InputError
from ovow.scene import Camera, Lighting


@dataclass(frozen=True)
class LightingConfig:
    """Defaults of the lighting stage."""

    width: int = 64  #: environment map width (longitude bins)
    height: int = 32  #: environment map height (latitude bins)
    max_frames: int = 12  #: frames sampled evenly for background pixels
    stride: int = 4  #: every stride-th pixel in both directions
    blur_bins: float = 1.5  #: Gaussian blur (bins) before picking the brightest direction


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] -> linear radiance (IEC 61966-2-1)."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def directions_to_equirect(d: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (int64) of unit directions (N, 3) on a (height, width) map, +Z at row 0."""
    lon = np.arctan2(d[:, 1], d[:, 0])  # [-pi, pi): column 0 at -pi
    colat = np.arccos(np.clip(d[:, 2], -1.0, 1.0))  # 0 at +Z
    col = np.minimum(((lon + np.pi) / (2 * np.pi) * width).astype(np.int64), width - 1)
    row = np.minimum((colat / np.pi * height).astype(np.int64), height - 1)
    return row, col


def equirect_directions(width: int, height: int) -> np.ndarray:
    """(height, width, 3) unit directions of the bin centres (inverse of :func:`directions_to_equirect`)."""
    lon = (np.arange(width) + 0.5) / width * 2 * np.pi - np.pi
    colat = (np.arange(height) + 0.5) / height * np.pi
    lon, colat = np.meshgrid(lon, colat)
    return np.stack([np.sin(colat) * np.cos(lon), np.sin(colat) * np.sin(lon), np.cos(colat)], axis=-1)


def estimate_lighting(seq, camera: Camera, background_masks: np.ndarray | None, *, up: np.ndarray | None = None,
                      config: LightingConfig = LightingConfig()) -> Lighting:
    """Equirectangular environment map, ambient and key-light direction from background pixels.

    Parameters
    ----------
    seq : :class:`~ovow.io.sequence.Sequence` (colour is used; depth is not needed)
    camera : :class:`Camera` with ``len(seq)`` frames
    background_masks : (T, H, W) bool, True on background pixels; None: every pixel counts
    up : (3,) world up direction splitting "above" from "below" when filling; default: the
        first camera's image-up direction (-Y in OpenCV)
    config : :class:`LightingConfig`

    Returns
    -------
    :class:`ovow.Lighting` with ``environment`` (height, width, 3) float32 linear RGB
    """
    T = len(seq)
    if camera.n_frames != T:
        raise InputError(f"camera has {camera.n_frames} frames but the sequence has {T}")
    if background_masks is not None and np.shape(background_masks) != (T, seq.height, seq.width):
        raise InputError(f"background_masks must be (T, H, W) = ({T}, {seq.height}, {seq.width}), "
                         f"got {np.shape(background_masks)}")
    up = -camera.camera_to_world(0)[:3, 1] if up is None else np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    W, H = config.width, config.height
    total = np.zeros((H * W, 3))
    count = np.zeros(H * W)
    s = config.stride
    rows, cols = np.mgrid[0:seq.height:s, 0:seq.width:s]
    for t in np.unique(np.linspace(0, T - 1, min(T, config.max_frames)).astype(int)):
        keep = np.ones(rows.shape, bool) if background_masks is None else np.asarray(background_masks[t])[::s, ::s]
        if not keep.any():
            continue
        K = camera.K[t]
        r, c = rows[keep], cols[keep]
        d_cam = np.stack([(c - K[0, 2]) / K[0, 0], (r - K[1, 2]) / K[1, 1], np.ones(len(r))], axis=1)
        d = d_cam @ camera.camera_to_world(t)[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        br, bc = directions_to_equirect(d, W, H)
        flat = br * W + bc
        lin = srgb_to_linear(seq[int(t)].color[r, c] / 255.0)
        np.add.at(total, flat, lin)
        np.add.at(count, flat, 1.0)
    seen = count > 0
    if not seen.any():
        return Lighting()  # nothing to learn from: the documented default light
    env = np.zeros((H * W, 3))
    env[seen] = total[seen] / count[seen, None]
    dirs = equirect_directions(W, H).reshape(-1, 3)
    above = dirs @ up > 0
    overall = env[seen].mean(axis=0)
    for half in (above, ~above):
        known = seen & half
        env[half & ~seen] = env[known].mean(axis=0) if known.any() else overall
    env = env.reshape(H, W, 3)
    weight = np.sin((np.arange(H) + 0.5) / H * np.pi)[:, None]  # solid angle of a bin ~ sin(colatitude)
    ambient = (env * weight[..., None]).sum(axis=(0, 1)) / (weight.sum() * W)
    return Lighting(env.astype(np.float32), ambient, _key_direction(env, seen.reshape(H, W), dirs, config))


def _key_direction(env: np.ndarray, seen: np.ndarray, dirs: np.ndarray, config: LightingConfig) -> np.ndarray:
    """Unit direction of the brightest seen region (luminance, blurred; wraps in longitude)."""
    from scipy.ndimage import gaussian_filter

    lum = env @ np.array([0.2126, 0.7152, 0.0722])
    lum = gaussian_filter(lum, config.blur_bins, mode=("nearest", "wrap"))
    lum = np.where(seen, lum, -np.inf)
    return dirs[int(np.argmax(lum))]


def rotate_lighting(lighting: Lighting, R: np.ndarray) -> Lighting:
    """The same light in a world rotated by ``R`` (3, 3): ``x_new = R @ x_old``.

    The map is resampled (nearest bin): the new bin looking along ``d`` takes the old bin
    looking along ``R.T @ d``.
    """
    R = np.asarray(R, np.float64)
    env = lighting.environment
    if env is not None:
        H, W, _ = env.shape
        old = equirect_directions(W, H).reshape(-1, 3) @ R  # rows: R.T @ d
        r, c = directions_to_equirect(old, W, H)
        env = env[r, c].reshape(H, W, 3)
    sun = R @ lighting.sun_direction
    return Lighting(env, lighting.ambient, sun / np.linalg.norm(sun))
