"""Geometry helpers shared by the reconstruction stages: back-projection, rigid transforms,
surface sampling, and ray-cast rendering of meshes (for tests and benchmarks).

Conventions are those of :mod:`ovow.scene`: OpenCV camera (+Z forward), pixel centres at
integer coordinates, depth along the optical axis in metres, ``0`` where there is no reading.
"""

from __future__ import annotations

import numpy as np

from ovow.scene import Camera, Mesh
from ovow.surfaces import raycasting_scene


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points (N, 3); float32 points stay float32 (big voxel grids).

    Written as three broadcast products rather than ``points @ R.T``: a (N, 3) x (3, 3) BLAS call
    is no faster, and multi-threaded BLAS on a busy machine made it 40x slower.
    """
    points = np.asarray(points)
    if points.dtype != np.float32:
        points = points.astype(np.float64)
    R = T[:3, :3].astype(points.dtype)
    out = points[:, 0:1] * R[:, 0] + points[:, 1:2] * R[:, 1]
    out += points[:, 2:3] * R[:, 2]
    out += T[:3, 3].astype(points.dtype)
    return out


def horizontal_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3) rows: two orthonormal directions across the unit vector ``up`` (a right-handed
    frame with it: ``cross(row 0, row 1) == up``)."""
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(up, a)])


def under_seen(points: np.ndarray, seen: np.ndarray, up: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) bool: ``points`` straight below the seen points (their columns along ``up``, a voxel wide,
    small gaps closed) and no higher than the highest seen point. Not their convex outline: a
    dumbbell's bar does not make the space under it a column of the object."""
    from scipy import ndimage

    basis = horizontal_basis(up).T
    uv_seen, uv = seen @ basis, points @ basis.astype(points.dtype)
    lo = uv_seen.min(axis=0) - 2 * voxel
    cells = np.floor((uv_seen - lo) / voxel).astype(np.int64)
    shape = tuple(cells.max(axis=0) + 3)
    foot = np.zeros(shape, bool)
    foot[cells[:, 0], cells[:, 1]] = True
    foot = ndimage.binary_dilation(ndimage.binary_closing(foot, iterations=3), iterations=1)
    ij = np.floor((uv - lo) / voxel).astype(np.int64)
    ok = np.all((ij >= 0) & (ij < np.array(shape)), axis=1)
    under = np.zeros(len(points), bool)
    under[ok] = foot[ij[ok, 0], ij[ok, 1]]
    return under & (points @ up.astype(points.dtype) <= float(np.max(seen @ up)))


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None, *, stride: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels of a depth map (paper eq. 3).

    Parameters
    ----------
    depth : (H, W) float, metres along +Z, 0 (or non-finite) where there is no reading
    K : (3, 3) intrinsics
    mask : (H, W) bool, optional: only these pixels
    stride : keep every ``stride``-th pixel in both directions (a cheap, even subsample)

    Returns
    -------
    points : (N, 3) float64, camera frame, metres
    pixels : (N, 2) int64, (row, col) of each point
    """
    d = np.asarray(depth)[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask, bool)[::stride, ::stride]
    rows, cols = np.nonzero(valid)
    rows = rows * stride
    cols = cols * stride
    z = np.asarray(depth, np.float64)[rows, cols]
    x = (cols - K[0, 2]) * z / K[0, 0]
    y = (rows - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([rows, cols], axis=1)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel (row, col) rounded to the nearest pixel, and depth, of camera-frame points.

    Returns ``rows (N,) int64, cols (N,) int64, z (N,) float64``; points behind the camera
    get z <= 0 and arbitrary pixels (callers test z).
    """
    z = points_cam[:, 2]
    safe = np.where(z > 1e-9, z, 1e-9)
    cols = np.rint(points_cam[:, 0] * K[0, 0] / safe + K[0, 2]).astype(np.int64)
    rows = np.rint(points_cam[:, 1] * K[1, 1] / safe + K[1, 2]).astype(np.int64)
    return rows, cols, z


def depth_edges(depth: np.ndarray, jump: float, jump_rel: float) -> np.ndarray:
    """(H, W) bool: pixels with a 4-neighbour farther in depth than ``jump`` + ``jump_rel`` x depth (metres)."""
    tol = jump + jump_rel * depth
    out = np.zeros(depth.shape, bool)
    dy = np.abs(np.diff(depth, axis=0)) > np.minimum(tol[1:], tol[:-1])
    dx = np.abs(np.diff(depth, axis=1)) > np.minimum(tol[:, 1:], tol[:, :-1])
    out[1:] |= dy
    out[:-1] |= dy
    out[:, 1:] |= dx
    out[:, :-1] |= dx
    return out


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms taking points P (..., N, 3) onto Q (..., N, 3) in least squares."""
    p0, q0 = P.mean(axis=-2, keepdims=True), Q.mean(axis=-2, keepdims=True)
    u, _, vt = np.linalg.svd(np.swapaxes(P - p0, -1, -2) @ (Q - q0))
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    u[..., :, 2] *= d[..., None]  # a reflection is no rigid motion
    R = np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)
    T = np.zeros(P.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = q0[..., 0, :] - np.einsum("...ij,...j->...i", R, p0[..., 0, :])
    T[..., 3, 3] = 1.0
    return T


def sample_surface(mesh: Mesh, n: int, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points spread evenly over the surface and their outward unit normals, object frame.

    Returns ``points (n, 3), normals (n, 3)`` float64.
    """
    import trimesh

    tm = mesh.to_trimesh()
    points, faces = trimesh.sample.sample_surface_even(tm, n, seed=seed)
    if len(points) < n // 2:  # even sampling rejects too many on tiny meshes: top up uniformly
        points, faces = trimesh.sample.sample_surface(tm, n, seed=seed)
    return np.asarray(points), np.asarray(tm.face_normals[faces])


def _rays(camera: Camera, t: int) -> np.ndarray:
    """(H, W, 6) float32 rays in world: origin and a direction whose camera-Z component is 1."""
    K = camera.K[t]
    cols, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    d_cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(cols.shape)], axis=-1)
    c2w = camera.camera_to_world(t)
    d_world = d_cam @ c2w[:3, :3].T
    origin = np.broadcast_to(c2w[:3, 3], d_world.shape)
    return np.concatenate([origin, d_world], axis=-1).astype(np.float32)


def render_depth(meshes: list[Mesh], poses: list[np.ndarray], camera: Camera, t: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast depth and instance ids of world-placed meshes seen by ``camera`` at frame ``t``.

    Parameters
    ----------
    meshes : list of :class:`Mesh` in their object frames
    poses : list of (4, 4) object-to-world transforms, one per mesh
    camera : :class:`Camera`; frame ``t`` is used

    Returns
    -------
    depth : (H, W) float32 metres along the optical axis, 0 where no mesh is hit
    ids : (H, W) int32, ``i + 1`` where mesh ``i`` is the first hit, 0 elsewhere
    """
    o3d, scene = raycasting_scene((transform(mesh.vertices, pose), mesh.faces) for mesh, pose in zip(meshes, poses))
    hit = scene.cast_rays(o3d.core.Tensor(_rays(camera, t)))
    # directions have unit camera-Z, so the ray parameter is the depth along the optical axis
    t_hit = hit["t_hit"].numpy()
    geom = hit["geometry_ids"].numpy().astype(np.int64)
    found = np.isfinite(t_hit)
    depth = np.where(found, t_hit, 0.0).astype(np.float32)
    ids = np.where(found, geom + 1, 0).astype(np.int32)
    return depth, ids


def render_rgbd(meshes: list[Mesh], poses: np.ndarray, camera: Camera, *, colors: np.ndarray | None = None,
                background: np.ndarray | None = None):
    """An :class:`~ovow.io.sequence.ArraySequence` of ray-cast RGB-D frames with instance masks.

    Parameters
    ----------
    meshes : list of M :class:`Mesh`
    poses : (M, T, 4, 4) object-to-world per mesh and frame
    camera : :class:`Camera` with T frames
    colors : (M, 3) uint8 flat colour per mesh; default: each mesh's mean vertex colour (grey without)
    background : (H, W, 3) uint8 colour where nothing is hit (default black)

    Masks hold ``i + 1`` for mesh ``i``; a mesh meant as a backdrop (a ground slab) is simply
    one of the meshes, and callers ignore its id.
    """
    from ovow.io.sequence import ArraySequence

    poses = np.asarray(poses, np.float64)
    if colors is None:
        colors = np.array([m.vertex_colors[:, :3].mean(axis=0) if m.vertex_colors is not None else (128, 128, 128)
                           for m in meshes])
    palette = np.concatenate([np.zeros((1, 3)), np.asarray(colors, np.float64)]).astype(np.uint8)
    H, W = camera.height, camera.width
    bg = np.zeros((H, W, 3), np.uint8) if background is None else np.asarray(background, np.uint8)
    T = camera.n_frames
    depths = np.zeros((T, H, W), np.float32)
    masks = np.zeros((T, H, W), np.int32)
    rgb = np.zeros((T, H, W, 3), np.uint8)
    for t in range(T):
        depths[t], masks[t] = render_depth(meshes, list(poses[:, t]), camera, t)
        rgb[t] = np.where(masks[t][..., None] > 0, palette[masks[t]], bg)
    return ArraySequence(rgb, depths, K=camera.K[0], fps=30.0, masks=masks)
