"""Photometric loss PL (paper sec. 4.2): 100 x normalised RGB MSE, over the object masks.

The reconstruction is re-rendered from its own cameras (its estimate of the input
cameras) by ray casting (Open3D ``RaycastingScene``), unlit: each pixel takes the colour
of the surface it hits (texture when the mesh has one, else vertex colours, else mid
grey). Pixels that hit nothing are black. No shading is applied, so even the ground
truth has a small non-zero PL against shaded input frames; compare methods, not 0.
"""

from __future__ import annotations

import numpy as np

from ovow.scene import Mesh, Scene
from ovow.surfaces import raycasting_scene

#: colour of surfaces without vertex colours or texture (linear 0..1)
DEFAULT_GREY = 0.5


def _surface_colors(mesh: Mesh, faces: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """(N, 3) colours in [0, 1] at barycentric coordinates ``uvs`` (N, 2) of triangles ``faces`` (N,)."""
    tri = mesh.faces[faces]
    w = np.column_stack([1.0 - uvs.sum(axis=1), uvs])  # Open3D: p = (1-u-v) v0 + u v1 + v v2
    if mesh.texture is not None:
        tex_uv = np.einsum("nk,nkd->nd", w, mesh.uv[tri])
        h, wd = mesh.texture.shape[:2]
        col = np.clip(np.round(tex_uv[:, 0] * (wd - 1)), 0, wd - 1).astype(int)
        row = np.clip(np.round((1.0 - tex_uv[:, 1]) * (h - 1)), 0, h - 1).astype(int)
        return mesh.texture[row, col].astype(np.float64) / 255.0
    if mesh.vertex_colors is not None:
        return np.einsum("nk,nkd->nd", w, mesh.vertex_colors[tri][:, :, :3].astype(np.float64)) / 255.0
    return np.full((len(faces), 3), DEFAULT_GREY)


def render(scene: Scene, t: int, *, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unlit colour, instance-id and depth images of ``scene`` from its own camera at frame ``t``.

    Parameters
    ----------
    scale : image scale (0.5 renders at half width and height, with K scaled alike)

    Returns
    -------
    color : (H, W, 3) float64 in [0, 1], black where no object is hit
    ids : (H, W) int32, 1 + instance index, 0 where no object is hit
    depth : (H, W) float32 metres along the optical axis, 0 where no object is hit
    """
    import open3d as o3d

    cam = scene.camera
    width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
    K = cam.K[t].copy()
    # scale about pixel corners: centres at integer coordinates move by (s - 1) / 2
    K[:2] *= scale
    K[0, 2] += 0.5 * (scale - 1.0)
    K[1, 2] += 0.5 * (scale - 1.0)
    color = np.zeros((height, width, 3))
    ids = np.zeros((height, width), np.int32)
    if not scene.instances:
        return color, ids, np.zeros((height, width), np.float32)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(cam.world_to_camera[t]), width, height
    )
    # one ray-casting scene for all instances: each ray reports the nearest hit and its geometry (instance index)
    _, raycaster = raycasting_scene(((inst.world_vertices(t), inst.mesh.faces) for inst in scene.instances),
                                    "photometric loss (ovow.bench)")
    hit = raycaster.cast_rays(rays)
    t_hit = hit["t_hit"].numpy()
    gids = hit["geometry_ids"].numpy().astype(np.int64)
    prims = hit["primitive_ids"].numpy().astype(np.int64)
    uvs = hit["primitive_uvs"].numpy()
    for i in range(len(scene.instances)):
        mine = np.isfinite(t_hit) & (gids == i)
        if mine.any():
            ids[mine] = i + 1
            color[mine] = _surface_colors(scene.instances[i].mesh, prims[mine], uvs[mine])
    # ray directions are not unit length: depth along the optical axis is t_hit times their camera z
    direction = rays.numpy()[:, :, 3:] @ cam.world_to_camera[t][:3, :3].T
    depth = np.where(ids > 0, t_hit * direction[:, :, 2], 0.0).astype(np.float32)
    return color, ids, depth


def photometric_loss(rendered: np.ndarray, target: np.ndarray, mask: np.ndarray) -> float:
    """100 x mean squared RGB error over ``mask``, colours normalised to [0, 1].

    Parameters
    ----------
    rendered, target : (..., H, W, 3) float in [0, 1] or uint8 (divided by 255)
    mask : (..., H, W) bool, the pixels compared

    Returns NaN when the mask is empty.
    """
    rendered, target = (np.asarray(x) for x in (rendered, target))
    rendered = rendered / 255.0 if rendered.dtype == np.uint8 else rendered.astype(np.float64)
    target = target / 255.0 if target.dtype == np.uint8 else target.astype(np.float64)
    mask = np.asarray(mask, bool)
    if not mask.any():
        return float("nan")
    return 100.0 * float(np.mean((rendered[mask] - target[mask]) ** 2))
