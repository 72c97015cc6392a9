"""Methods ``ovow bench`` can score: the ovow pipeline, noisy ground truth, and a trivial floor.

A method is a function ``(sequence_dir, gt, *, seed, masks) -> Scene`` registered in
:data:`METHODS`. ``gt`` is only for methods that are *defined* from the ground truth
(``gt-noise``); the others read the input sequence alone.

- ``ovow``: :func:`ovow.reconstruct` on the input sequence.
- ``gt-noise``: the ground truth with seeded noise (:class:`NoiseConfig`): tests the
  metrics and the runner, and shows what 1 cm / 2 deg / 5 % errors cost in each metric.
- ``hull-baseline``: per instance mask of frame 0, the convex hull of its back-projected
  depth points extended down to the ground plane, tracked by frame-to-frame ICP
  (:class:`HullConfig`). Issue 6: "every number has its floor next to it".
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovow.errors import InputError
from ovow.recon.geometry import backproject
from ovow.recon.threads import open3d_seeded
from ovow.scene import Camera, Ground, Instance, Mesh, Motion, Scene, make_pose

Method = Callable[..., Scene]


def scene_seed(name: str, seed: int = 0) -> int:
    """A stable per-scene seed from a scene name (same name, same noise, on every run)."""
    return (zlib.crc32(name.encode()) + 7919 * seed) % 2**31


# --------------------------------------------------------------------------- gt-noise


@dataclass(frozen=True)
class NoiseConfig:
    """Noise of the ``gt-noise`` method (not from the paper: sized like a good tracker's errors)."""

    #: RMS translation noise per pose (m)
    translation: float = 0.01
    #: RMS rotation noise per pose (deg), about the object's centre
    rotation_deg: float = 2.0
    #: each mesh is scaled about its centre by a factor drawn uniformly from this range
    scale: tuple[float, float] = (0.95, 1.05)


def _noise_pose(rng: np.random.Generator, center: np.ndarray, config: NoiseConfig) -> tuple[np.ndarray, np.ndarray]:
    """(world translation offset (4, 4), object-frame rotation about ``center`` (4, 4))."""
    from scipy.spatial.transform import Rotation

    dR = Rotation.from_rotvec(rng.normal(0.0, np.radians(config.rotation_deg) / np.sqrt(3), 3)).as_matrix()
    shift = make_pose(t=rng.normal(0.0, config.translation / np.sqrt(3), 3))
    return shift, make_pose(dR, center - dR @ center)


def gt_noise(gt: Scene, *, seed: int = 0, config: NoiseConfig | None = None) -> Scene:
    """The ground truth with seeded pose jitter and mesh scale; static objects stay static.

    Static instances get one pose perturbation for all frames, moving ones a new one per
    frame; deformable vertices are scaled like the mesh. Deterministic for ``seed``.
    """
    config = config or NoiseConfig()
    rng = np.random.default_rng(seed)
    instances = []
    for inst in gt.instances:
        center = inst.mesh.vertices.mean(axis=0)
        s = rng.uniform(*config.scale)
        mesh = inst.mesh.with_vertices(center + s * (inst.mesh.vertices - center))
        vertices = None if inst.vertices is None else center + s * (inst.vertices - center)
        if inst.motion == Motion.STATIC:
            shift, rot = _noise_pose(rng, center, config)
            poses = shift @ inst.poses @ rot
        else:
            noise = [_noise_pose(rng, center, config) for _ in range(inst.n_frames)]
            poses = np.stack([shift @ pose @ rot for pose, (shift, rot) in zip(inst.poses, noise)])
        instances.append(dataclasses.replace(inst, mesh=mesh, poses=poses, vertices=vertices))
    return gt.with_instances(instances).with_meta(method="gt-noise", noise=dataclasses.asdict(config), seed=seed)


# --------------------------------------------------------------------------- hull-baseline


@dataclass(frozen=True)
class HullConfig:
    """Settings of the ``hull-baseline`` method."""

    #: instances with fewer valid depth pixels in frame 0 are dropped (paper's tau_area = 200 px
    #: at 512 x 512; scaled by the image area for other sizes)
    min_pixels: int = 200
    #: RANSAC inlier distance of the ground plane fit to the background pixels (m)
    plane_distance: float = 0.01
    #: voxel size of the point clouds tracked by ICP (m)
    voxel: float = 0.005
    #: ICP correspondence distance (m)
    icp_distance: float = 0.02
    #: an object is rigid when its centre moves more than this (m) or turns more than ``move_deg``
    move_distance: float = 0.02
    move_deg: float = 5.0


def _ground_plane(points: np.ndarray, distance: float) -> tuple[np.ndarray, float]:
    """Plane ``n . x + d = 0`` (camera frame) through the background points, oriented towards the camera."""
    if len(points) < 3:
        raise InputError("hull-baseline: frame 0 has no background depth to fit the ground plane to")
    with open3d_seeded(0, "the hull baseline") as o3d:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        (a, b, c, d), _ = cloud.segment_plane(distance_threshold=distance, ransac_n=3, num_iterations=1000)
    n = np.array([a, b, c])
    norm = np.linalg.norm(n)
    n, d = n / norm, d / norm
    if d < 0:  # the camera (origin) is above the ground
        n, d = -n, -d
    return n, float(d)


def _hull_mesh(points: np.ndarray, colors: np.ndarray, normal: np.ndarray, offset: float) -> Mesh:
    """Convex hull of the points and their drops onto the ground plane, coloured by the nearest point."""
    import trimesh
    from scipy.spatial import cKDTree

    dropped = points - np.outer(points @ normal + offset, normal)
    hull = trimesh.convex.convex_hull(np.concatenate([points, dropped]))
    nearest = cKDTree(points).query(hull.vertices)[1]
    rgba = np.column_stack([colors[nearest], np.full(len(nearest), 255)]).astype(np.uint8)
    return Mesh(hull.vertices, hull.faces, vertex_colors=rgba)


def _track(seq, label_id: int, K: np.ndarray, start: np.ndarray, config: HullConfig) -> np.ndarray:
    """(T, 4, 4) camera-frame motion of one mask id, frame-to-frame point-to-point ICP."""
    import open3d as o3d

    def cloud(frame):
        pts = backproject(frame.depth, K, frame.mask == label_id)[0]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        return pc.voxel_down_sample(config.voxel) if len(pts) else pc

    motion = [np.eye(4)]
    previous = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(start))
    previous = previous.voxel_down_sample(config.voxel)
    velocity = np.eye(4)
    for t in range(1, len(seq)):
        current = cloud(seq[t])
        if len(current.points) < 30 or len(previous.points) < 30:  # occluded: hold the pose
            motion.append(motion[-1])
            continue
        result = o3d.pipelines.registration.registration_icp(
            previous, current, config.icp_distance, velocity,
            o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        )
        velocity = np.asarray(result.transformation)
        motion.append(velocity @ motion[-1])
        previous = current
    return np.stack(motion)


def hull_baseline(seq_dir: Path, *, config: HullConfig | None = None, masks: str = "gt") -> Scene:
    """The trivial floor of issue 6 on an RGB-D sequence with instance masks.

    The world is the camera frame of frame 0 and the camera is assumed static
    (``world_to_camera`` is the identity for every frame): the baseline estimates no
    camera motion. Objects whose tracked motion stays under :class:`HullConfig`'s
    thresholds are static, locked to their frame-0 pose.
    """
    from scipy.spatial.transform import Rotation

    from ovow.io.sequence import open_sequence

    config = config or HullConfig()
    seq = open_sequence(seq_dir)
    if masks != "gt" or not seq.has_masks or not seq.has_depth:
        raise InputError(
            f"hull-baseline needs depth and instance masks; {seq_dir} has depth={seq.has_depth}, "
            f"masks={seq.has_masks and masks == 'gt'} (run it with --masks gt on RGB-D input)"
        )
    first = seq[0]
    K = np.asarray(seq.K, np.float64)
    normal, offset = _ground_plane(backproject(first.depth, K, first.mask == 0)[0], config.plane_distance)
    instances = []
    min_pixels = config.min_pixels * seq.width * seq.height / 512**2
    for label_id in (int(i) for i in np.unique(first.mask) if i > 0):
        select = first.mask == label_id
        points = backproject(first.depth, K, select)[0]
        if len(points) < max(min_pixels, 4):
            continue
        v, u = np.nonzero(select & (first.depth > 0))
        mesh = _hull_mesh(points, first.color[v, u], normal, offset)
        center = mesh.vertices.mean(axis=0)
        mesh = mesh.with_vertices(mesh.vertices - center)
        base = make_pose(t=center)
        motion = _track(seq, label_id, K, points, config)
        poses = motion @ base
        moved = np.linalg.norm(poses[:, :3, 3] - center, axis=1).max()
        turned = np.degrees(Rotation.from_matrix(motion[:, :3, :3]).magnitude()).max()
        kind = Motion.RIGID if moved > config.move_distance or turned > config.move_deg else Motion.STATIC
        if kind == Motion.STATIC:
            poses = np.repeat(base[None], len(seq), axis=0)
        instances.append(Instance(f"object_{label_id}", kind, mesh, poses, description="hull baseline"))
    camera = Camera.static(K, len(seq), seq.width, seq.height)
    return Scene(tuple(instances), camera, Ground(normal, offset), fps=seq.fps, meta={"method": "hull-baseline"})


# --------------------------------------------------------------------------- registry


def without_masks(seq):
    """The same lazy sequence with its instance masks hidden (``--masks none``)."""
    from ovow.io.sequence import Sequence

    class _Unmasked(Sequence):
        kind = seq.kind

        def _read(self, j: int):
            color, depth, _, timestamp = seq._read(j)
            return color, depth, None, timestamp

    out = _Unmasked(n_frames=0, width=seq.width, height=seq.height, fps=seq.fps, K=seq.K,
                    source=seq.source, has_depth=seq.has_depth, has_masks=False, notes=seq.notes)
    out._frames = seq._frames  # the same source frames, in the same order
    return out


def _run_ovow(seq_dir: Path, gt: Scene, *, seed: int, masks: str) -> Scene:
    import ovow

    source = seq_dir if masks == "gt" else without_masks(ovow.open_sequence(seq_dir))
    # no result cache: the runtime column must measure the reconstruction, not a cache hit
    return ovow.reconstruct(source, cache=False)


def _run_gt_noise(seq_dir: Path, gt: Scene, *, seed: int, masks: str) -> Scene:
    return gt_noise(gt, seed=seed)


def _run_hull(seq_dir: Path, gt: Scene, *, seed: int, masks: str) -> Scene:
    return hull_baseline(seq_dir, masks=masks)


#: name -> function(sequence_dir, gt, *, seed, masks) -> Scene
METHODS: dict[str, Method] = {"ovow": _run_ovow, "gt-noise": _run_gt_noise, "hull-baseline": _run_hull}
