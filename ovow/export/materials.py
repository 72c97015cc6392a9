"""Appearance helpers shared by the exporters: colours, colour spaces and textures.

An instance's appearance is its mesh's vertex colours (``(V, 4)`` uint8 RGBA, sRGB
encoded as images are) and/or a texture (``(H, W, 3)`` uint8 sRGB) with per-vertex
``uv``. Formats that hold one colour per geometry (URDF ``<material>``, MuJoCo
``rgba``) get the plain mean of what the mesh carries; USD gets per-vertex
``displayColor`` in linear RGB, which is how USD renderers read ``color3f`` values.
"""

from __future__ import annotations

import numpy as np

from ovow.scene import Mesh

#: RGBA in [0, 1] for a mesh with neither vertex colours nor a texture (neutral light grey)
DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Linear-light values of sRGB-encoded colours ``c`` in [0, 1] (IEC 61966-2-1), any shape."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_to_linear`."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(np.maximum(c, 0.0), 1.0 / 2.4) - 0.055)


def base_rgba(mesh: Mesh) -> np.ndarray:
    """(4,) float64 sRGB RGBA in [0, 1]: one colour that stands for the whole mesh.

    The mean vertex colour when the mesh has vertex colours, else the mean texel of
    its texture (opaque), else :data:`DEFAULT_RGBA`.
    """
    if mesh.vertex_colors is not None:
        return mesh.vertex_colors.astype(np.float64).mean(axis=0) / 255.0
    if mesh.texture is not None:
        rgb = mesh.texture.reshape(-1, 3).astype(np.float64).mean(axis=0) / 255.0
        return np.append(rgb, 1.0)
    return np.array(DEFAULT_RGBA)


def vertex_rgba_linear(mesh: Mesh) -> np.ndarray | None:
    """(V, 4) float32 RGBA: linear RGB and straight alpha from the vertex colours, or None."""
    if mesh.vertex_colors is None:
        return None
    rgba = mesh.vertex_colors.astype(np.float64) / 255.0
    rgba[:, :3] = srgb_to_linear(rgba[:, :3])
    return rgba.astype(np.float32)


def texture_png(mesh: Mesh) -> bytes:
    """The mesh's texture encoded as PNG bytes (deterministic for the same image)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(mesh.texture[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("OpenCV could not encode the texture as PNG")
    return buf.tobytes()


def format_rgba(rgba: np.ndarray) -> str:
    """``"r g b a"`` with 6 decimals, as URDF and MJCF attributes want it."""
    return " ".join(f"{float(x):.6f}" for x in np.clip(rgba, 0.0, 1.0))
