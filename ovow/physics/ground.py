"""Ground plane estimation (paper section 3.4, eq. 10) and alignment of the world to z = 0, +Z up."""

from __future__ import annotations

import dataclasses

import numpy as np

from ovow.errors import AssemblyError
from ovow.physics.config import AssemblyConfig
from ovow.recon.threads import open3d_seeded
from ovow.scene import Camera, Ground, Scene, invert_se3


def plane_candidates(
    points: np.ndarray, n_plane: int, threshold: float, iterations: int, seed: int, max_points: int | None = None
) -> list[dict]:
    """Up to ``n_plane`` planes found by iterative RANSAC, each one's inliers removed before the next.

    Parameters
    ----------
    points : (N, 3) float64, world, metres
    threshold : inlier distance (m)
    max_points : search a seeded random subset of at most this many points (speed); None: all

    Returns
    -------
    list of ``{"normal": (3,), "offset": float, "inliers": int}`` with unit normals, in RANSAC order.
    """
    remaining = np.asarray(points, np.float64)
    if max_points is not None and len(remaining) > max_points:
        remaining = remaining[np.random.default_rng(seed).choice(len(remaining), max_points, replace=False)]
    planes = []
    with open3d_seeded(seed, "ground plane estimation") as o3d:
        for _ in range(n_plane):
            if len(remaining) < 3:
                break
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
            # 0.9999 confidence lets RANSAC stop early once a plane is found (Open3D's default never does)
            model, inliers = pcd.segment_plane(float(threshold), 3, int(iterations), 0.9999)
            model = np.asarray(model, np.float64).ravel()
            norm = np.linalg.norm(model[:3])
            if len(inliers) < 3 or norm < 1e-12:
                break
            planes.append({"normal": model[:3] / norm, "offset": float(model[3] / norm), "inliers": len(inliers)})
            keep = np.ones(len(remaining), bool)
            keep[np.asarray(inliers)] = False
            remaining = remaining[keep]
    return planes


def hull_planes(points: np.ndarray, n_plane: int, band: float, keep=None) -> list[dict]:
    """Up to ``n_plane`` faces of the convex hull of ``points``, the most populated first.

    Without a scene cloud the ground must be found among the objects' own points, where
    a tilted plane slicing through curved surfaces can hold more RANSAC inliers than the
    sparse contact layer. The plane every object rests on supports their union, so it is
    a face of the union's convex hull; the hull's faces holding the most points within
    ``band`` (m) are candidates, coplanar triangles counted once. ``keep(normal, offset)``
    can reject faces first (normal pointing into the hull: the side the points are on).

    Returns
    -------
    list of ``{"normal": (3,), "offset": float, "inliers": int}`` like :func:`plane_candidates`.
    """
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(points).equations  # (F, 4): n . x + d <= 0 inside, n outward
    except QhullError:  # flat or degenerate: no faces to offer
        return []
    counts = np.zeros(len(eq), int)
    for start in range(0, len(points), 4096):  # chunks keep the (chunk, F) matrix small
        counts += (points[start : start + 4096] @ eq[:, :3].T + eq[:, 3] >= -band).sum(axis=0)
    planes: list[dict] = []
    for f in np.argsort(-counts, kind="stable"):
        normal, offset = -eq[f, :3], -float(eq[f, 3])  # inward: the side the points are on
        if keep is not None and not keep(normal, offset):
            continue
        if any(p["normal"] @ normal > np.cos(np.radians(1.0)) and abs(p["offset"] - offset) < band for p in planes):
            continue
        planes.append({"normal": normal, "offset": offset, "inliers": int(counts[f])})
        if len(planes) == n_plane:
            break
    return planes


def orient_up(normal: np.ndarray, offset: float, camera: Camera) -> tuple[np.ndarray, float]:
    """Camera-up prior (eq. 10): flip the plane when its normal points down in the images.

    The camera is OpenCV (+Y down), so a floor normal seen from above has a negative y
    component in camera coordinates; the median over frames decides. A camera looking
    straight down sees the normal along its axis (y ~ 0, undecided), so there the side
    the camera is on decides instead (extension: the camera is above the floor).
    """
    normal_cam_y = float(np.median(camera.world_to_camera[:, 1, :3] @ normal))
    if abs(normal_cam_y) < np.sin(np.radians(10.0)):
        flip = np.median(camera.centers @ normal + offset) < 0
    else:
        flip = normal_cam_y > 0
    return (-normal, -offset) if flip else (normal, offset)


def seen_from_above(normal: np.ndarray, offset: float, camera: Camera, max_roll_deg: float) -> bool:
    """Whether the video could have filmed this plane as the floor: camera above it, image upright.

    The camera centres must lie above the plane (median over frames), and the normal must
    point up in the images within ``max_roll_deg`` of the image's vertical (cameras are
    held without much roll), which rules out the side faces of objects lined up in a row.
    """
    height = np.median(camera.centers @ normal + offset)
    normal_cam = camera.world_to_camera[:, :3, :3] @ normal
    sideways = np.median(np.abs(normal_cam[:, 0]) / np.maximum(np.linalg.norm(normal_cam[:, :2], axis=1), 1e-12))
    return bool(height > 0 and sideways <= np.sin(np.radians(max_roll_deg)))


def score_plane(normal: np.ndarray, offset: float, objects: list[np.ndarray], tol: float, p: float) -> tuple[float, float]:
    """Above-plane ratio r_j and contact proximity d~_j of one candidate (section 3.4).

    r_j is the fraction of all object points with signed distance >= -tol. The contact
    proximity is taken per object, then the median over objects: an object's contact is
    its ``p`` quantile of *signed* distance (its bottom, which is ~0 when it rests on the
    plane, negative when the plane cuts through it), and d~_j is the median of their
    magnitudes. The median makes the ground the plane most objects rest on: one sunk or
    lifted object, or the face of a single box, does not move it. The signed quantile
    (rather than the paper's bottom p of |distance|) keeps planes that slice through
    objects from scoring as contact.

    Parameters
    ----------
    objects : list of (N_i, 3) float64 world points, one array per object
    tol : distance (m) below the plane still counted as above
    """
    signed = [pts @ normal + offset for pts in objects]
    ratio = float((np.concatenate(signed) >= -tol).mean())
    contact = [abs(float(np.quantile(d, p))) for d in signed]
    return ratio, float(np.median(contact))


def estimate_ground(
    points: np.ndarray,
    objects: list[np.ndarray],
    camera: Camera,
    diagonal: float,
    config: AssemblyConfig,
    *,
    search: list[np.ndarray] | None = None,
    hull: np.ndarray | None = None,
) -> tuple[Ground, dict]:
    """The ground plane of the scene: RANSAC candidates, oriented and scored (eq. 10).

    Parameters
    ----------
    points : (N, 3) float64 world points the plane is refined on (the scene cloud, or object points)
    objects : list of (N_i, 3) float64 world points of the (static) objects, used for scoring
    camera : the scene camera (for the camera-up prior)
    diagonal : scene diagonal (m); tolerances are fractions of it
    search : point sets searched by RANSAC for N_plane candidates each (default: ``[points]``)
    hull : points whose N_plane most populated convex hull faces are candidates too

    Returns
    -------
    (Ground, info) where info records every candidate (``{"0": {...}, ...}``) and the one chosen.
    """
    band = config.plane_threshold * diagonal
    planes = []
    for pts in [points] if search is None else search:
        planes += plane_candidates(pts, config.n_plane, band, config.ransac_iterations, config.seed, config.ransac_points)
    if hull is not None:
        planes += hull_planes(
            hull, config.n_plane, band, lambda n, d: seen_from_above(n, d, camera, config.max_camera_roll_deg)
        )
    if not planes:
        raise AssemblyError(
            f"no ground plane found in {len(points)} points; pass the scene point cloud (cloud=..., "
            "or --cloud FILE) or use ground='scene' to keep the scene's ground"
        )
    # a candidate is known to within its RANSAC band, so "above" allows that much (eps at least)
    tol = max(config.eps * diagonal, band)
    for plane in planes:
        plane["normal"], plane["offset"] = orient_up(plane["normal"], plane["offset"], camera)
        plane["above_ratio"], plane["proximity_m"] = score_plane(
            plane["normal"], plane["offset"], objects, tol, config.p_contact
        )
        plane["seen_from_above"] = seen_from_above(plane["normal"], plane["offset"], camera, config.max_camera_roll_deg)
    # jointly: among floors the camera films from above (all candidates if none is), the
    # closest contact wins; candidates within tol of it are decided by the above-plane ratio
    pool = [i for i, p in enumerate(planes) if p["seen_from_above"]] or list(range(len(planes)))
    best = min(planes[i]["proximity_m"] for i in pool)
    contenders = [i for i in pool if planes[i]["proximity_m"] <= best + tol]
    chosen = max(contenders, key=lambda i: planes[i]["above_ratio"])
    normal, offset = _refine(points, planes[chosen]["normal"], planes[chosen]["offset"], config, diagonal)
    info = {
        "chosen": chosen,
        "candidates": {
            str(k): {
                "normal": p["normal"].tolist(),
                "offset": p["offset"],
                "inliers": p["inliers"],
                "above_ratio": p["above_ratio"],
                "proximity_m": p["proximity_m"],
                "seen_from_above": p["seen_from_above"],
            }
            for k, p in enumerate(planes)
        },
    }
    return Ground(normal, offset), info


def _refine(points: np.ndarray, normal: np.ndarray, offset: float, config: AssemblyConfig, diagonal: float):
    """The chosen plane refitted by RANSAC in bands 5x and 25x narrower around it.

    The wide band that finds the plane also takes in points just above it (the lowest
    ring of a sphere, depth noise), and a slightly tilted plane through them can hold more
    inliers than the true contact layer; narrower bands keep the contact layer only. A
    narrower fit is kept while it still holds a fifth of the band's points (on noisy
    depth the layer is thicker than the band and the wider fit stays).
    """
    band = config.plane_threshold * diagonal
    for _ in range(2):
        near = points[np.abs(points @ normal + offset) <= band]
        band /= 5.0
        refined = plane_candidates(near, 1, band, config.ransac_iterations, config.seed)
        if not refined or refined[0]["inliers"] < 0.2 * len(near):
            break
        n2, d2 = refined[0]["normal"], refined[0]["offset"]
        if np.dot(n2, normal) < 0:
            n2, d2 = -n2, -d2
        if np.dot(n2, normal) < np.cos(np.radians(5.0)):
            break
        normal, offset = n2, d2
    return normal, offset


def alignment(ground: Ground) -> np.ndarray:
    """(4, 4) rigid transform taking ``ground`` to z = 0 with its normal to +Z.

    The rotation is the smallest one taking the normal to +Z (no spin about the
    vertical), then the plane is shifted to z = 0.
    """
    from scipy.spatial.transform import Rotation

    up = np.array([0.0, 0.0, 1.0])
    n = ground.normal
    if np.dot(n, up) < -1 + 1e-12:  # antiparallel: any half turn about a horizontal axis
        R = Rotation.from_rotvec(np.pi * np.array([1.0, 0.0, 0.0])).as_matrix()
    else:
        R = Rotation.align_vectors(up[None], n[None])[0].as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    # a point x on the plane has n.x = -offset, so (R x)_z = -offset
    T[2, 3] = ground.offset
    return T


def apply_alignment(scene: Scene, T: np.ndarray) -> Scene:
    """The scene moved rigidly by ``T`` (4, 4): poses := T @ poses, extrinsics := E @ inv(T), ground := z = 0.

    The lighting turns with the world: the environment map and key light are world directions.
    """
    from ovow.recon.lighting import rotate_lighting

    instances = [dataclasses.replace(inst, poses=T @ inst.poses) for inst in scene.instances]
    camera = dataclasses.replace(scene.camera, world_to_camera=scene.camera.world_to_camera @ invert_se3(T))
    lighting = rotate_lighting(scene.lighting, T[:3, :3])
    return dataclasses.replace(scene, instances=tuple(instances), camera=camera, ground=Ground(), lighting=lighting)
