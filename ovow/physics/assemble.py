"""Physics-grounded scene assembly (stage 4 of the paper, section 3.4).

1. Ground plane: N_plane RANSAC candidates from the scene cloud (or the objects' points),
   scored by above-plane ratio and contact proximity, sign from the camera-up prior
   (eq. 10); the whole scene (objects and cameras) is then moved so the plane is z = 0, +Z up.
2. Contact projection (eq. 11-12): each object's bottom set is lifted out of, or lowered
   onto (at most delta_max), its support, lowest objects first.
3. Inter-object support (eq. 13): an object within tau_contact of the upward surface of
   an already settled object rests on it (stacking); N_asm passes per frame.
4. Static objects are settled once (static pose locking keeps one pose); movers are
   settled per frame, then their corrected height is smoothed over the frames in contact
   under the constraint that no frame penetrates its support by more than eps, so the
   per-frame rule adds no jitter (see :func:`smooth_corrections`).

Extensions to the paper, each a documented :class:`AssemblyConfig` field: static objects
settle without the delta_max cap (``cap_static``), a mover that never touches anything is
offset whole (``offset_movers``), an object tilted a little on the ground is first laid
flat on its nearest resting face, one that holds its centre of mass through a small tilt
(``level_tilt_deg``, ``level_hold_deg``, see
:func:`ovow.physics.contact.level_on_ground`), an object on the ground whose contact does not
hold its centre of mass gets a flat foot under it (``foot_max``, see :mod:`ovow.physics.foot`),
a drop stops on the first surface below, floor
candidates must be filmed from above (``max_camera_roll_deg``), candidates are scored
per object (see :func:`ovow.physics.ground.score_plane`), and a static or rigid object that
placing left sharing volume with a deformable at the first frame is cut by it
(:func:`ovow.recon.overlap.cut_by_deformables`: the flex would start inside it and push it over).

What changed is recorded in ``scene.meta["assembly"]`` (``ovow inspect`` shows it).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Mapping

import numpy as np

from ovow.errors import AssemblyError
from ovow.physics.config import AssemblyConfig, with_overrides
from ovow.physics.contact import Body, ContactCloud, Settled, level_on_ground, settle_frame
from ovow.physics.foot import add_feet
from ovow.physics.ground import alignment, apply_alignment, estimate_ground
from ovow.progress import progress
from ovow.scene import Motion, Scene, thaw


def assemble(scene: Scene, *, cloud: np.ndarray | None = None, config: AssemblyConfig | None = None, **overrides) -> Scene:
    """The scene placed on a gravity-aligned ground plane, resting and stacked without gaps or overlaps.

    Parameters
    ----------
    scene : the reconstructed scene, in any world frame (e.g. camera 0's)
    cloud : (N, 3) float64, world points of the whole input (ground included), metres,
        e.g. back-projected depth; when None the objects' own points are searched for the
        plane they rest on
    config : :class:`~ovow.physics.config.AssemblyConfig` (default: the paper's); ``overrides`` replace its fields
        (``assemble(scene, eps=0.004, n_asm=3)``)

    Returns
    -------
    A new :class:`~ovow.Scene` with ground z = 0 (+Z up), poses and camera extrinsics moved
    with the world, and ``meta["assembly"]`` recording the ground and every correction.
    """
    config = with_overrides(config or AssemblyConfig(), overrides)
    if not scene.instances:
        raise AssemblyError("the scene has no instances; there is nothing to place on a ground plane")
    diagonal = scene_diagonal(scene)
    if not diagonal > 0:
        raise AssemblyError("the scene's objects span no volume (diagonal 0); check the instance meshes and poses")
    clouds = [ContactCloud(inst.mesh, config.contact_points, config.seed + i) for i, inst in enumerate(scene.instances)]

    ground_info = {"source": "scene", "normal": scene.ground.normal.tolist(), "offset": scene.ground.offset}
    ground = scene.ground
    if config.ground == "auto":
        ground, found = _find_ground(scene, clouds, cloud, diagonal, config)
        ground_info.update(found, normal=ground.normal.tolist(), offset=ground.offset)
    T = alignment(ground)
    ground_info["tilt_deg"] = float(np.degrees(np.arccos(np.clip(ground.normal[2], -1.0, 1.0))))
    ground_info["align"] = T.tolist()
    aligned = apply_alignment(scene, T)
    aligned, levelled = level_on_ground(
        aligned, config.level_tilt_deg, config.tau_contact * diagonal, config.level_min_face, config.level_min_tilt_deg,
        config.level_hold_deg,
    )

    dz, records, on_ground = _settle(aligned, clouds, diagonal, config)
    shifted = shift_z(aligned, dict(zip(aligned.labels, dz)))
    feet = {}
    if config.foot_max > 0:
        shifted, feet = add_feet(shifted, on_ground, config.eps * diagonal, config.foot_tilt_deg, config.foot_max)
    cuts = []
    if any(inst.motion == Motion.DEFORMABLE for inst in shifted.instances):
        from ovow.recon.overlap import cut_by_deformables

        # placing moved the solids (levelled, lifted, dropped): a flex must not start inside one
        instances, cuts = cut_by_deformables(shifted.instances)
        shifted = shifted.with_instances(instances)
    meta = thaw(scene.meta)
    meta["assembly"] = {
        "objects": records,
        "ground": ground_info,
        "levelled_deg": levelled,
        "feet_m": feet,
        "deformable_cuts": cuts,
        "diagonal_m": diagonal,
        "tolerances_m": {k: getattr(config, k) * diagonal for k in ("eps", "delta_max", "tau_contact")},
        "config": dataclasses.asdict(config),
    }
    return dataclasses.replace(shifted, meta=meta)


def shift_z(scene: Scene, dz: Mapping[str, float | np.ndarray]) -> Scene:
    """A copy of ``scene`` with each instance named in ``dz`` moved by ``dz[label]`` along world +Z.

    ``dz[label]`` is metres: a scalar (every frame) or a (T,) array (per frame). Other instances are kept.
    """
    instances = []
    for inst in scene.instances:
        if inst.label in dz:
            poses = inst.poses.copy()
            poses[:, 2, 3] += dz[inst.label]
            inst = dataclasses.replace(inst, poses=poses)
        instances.append(inst)
    return scene.with_instances(instances)


def scene_diagonal(scene: Scene) -> float:
    """:attr:`Scene.diagonal`, from each rigid shape's convex hull vertices (the same AABB under
    any rigid motion, at a fraction of the points); deformables use all their vertices."""
    from scipy.spatial import ConvexHull, QhullError

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for inst in scene.instances:
        if inst.vertices is None:
            local = inst.mesh.vertices
            try:
                local = local[ConvexHull(local).vertices]
            except QhullError:  # flat: keep every vertex
                pass
            poses = np.unique(inst.poses, axis=0)  # a static object has one
            # one GEMM: column 3t + k holds the world coordinate k at pose t (before translation)
            world = (local @ poses[:, :3, :3].transpose(2, 0, 1).reshape(3, -1)).reshape(len(local), -1, 3)
            world = world + poses[:, :3, 3]
        else:
            world = np.einsum("tij,tvj->tvi", inst.poses[:, :3, :3], inst.vertices) + inst.poses[:, None, :3, 3]
        lo = np.minimum(lo, world.reshape(-1, 3).min(axis=0))
        hi = np.maximum(hi, world.reshape(-1, 3).max(axis=0))
    return float(np.linalg.norm(hi - lo))


def load_cloud(path) -> np.ndarray:
    """(N, 3) float64 points from ``.npy`` (an (N, 3) array) or any point cloud file Open3D reads (.ply, .pcd, .xyz)."""
    from pathlib import Path

    from ovow.errors import InputError, require

    path = Path(path)
    if not path.is_file():
        raise InputError(f"point cloud {path} does not exist; give a .npy (N, 3) array or a .ply / .pcd / .xyz file")
    if path.suffix.lower() == ".npy":
        points = np.load(path, allow_pickle=False)
    else:
        o3d = require("open3d", "reading point clouds")
        points = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise InputError(f"point cloud {path} must hold an (N, 3) array with N >= 3, got shape {points.shape}")
    return points


def _find_ground(scene: Scene, clouds: list[ContactCloud], cloud, diagonal: float, config: AssemblyConfig):
    """Ground of ``scene`` from ``cloud`` (or the objects' points at frame 0) and what was found."""
    points0 = []
    for inst, cc in zip(scene.instances, clouds):
        pts = cc.local(inst.local_vertices(0), rigid=inst.vertices is None).points
        points0.append(pts @ inst.poses[0, :3, :3].T + inst.poses[0, :3, 3])
    if cloud is None:
        # the union's hull faces hold the plane everything rests on; RANSAC on all points
        # holds the plane most objects rest on when one is sunk below it
        points, source = np.concatenate(points0), "objects"
        search, hull = [points], points
    else:
        points = np.asarray(cloud, np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise AssemblyError(f"cloud must be a finite (N, 3) array of world points, got shape {points.shape}")
        search, hull, source = [points], None, "cloud"
    # scored on every object at frame 0, not only static ones (the paper's V_static): the
    # median over objects needs votes, and movers mostly rest on the ground too
    ground, info = estimate_ground(points, points0, scene.camera, diagonal, config, search=search, hull=hull)
    info["source"] = source
    return ground, info


def _bodies(scene: Scene, clouds: list[ContactCloud], which: list[int], t: int, movable: bool, caps, dz) -> list[Body]:
    out = []
    for i in which:
        inst = scene.instances[i]
        local = clouds[i].local(inst.local_vertices(t), rigid=inst.vertices is None)
        pose = inst.poses[t]
        out.append(Body(inst.label, local, pose[:3, :3], pose[:3, 3], movable, caps[i], dz[i, t]))
    return out


def _settle(scene: Scene, clouds: list[ContactCloud], diagonal: float, config: AssemblyConfig):
    """(N, T) corrections along +Z and the per-object record of what changed."""
    n, T = len(scene.instances), scene.n_frames
    eps, tau = config.eps * diagonal, config.tau_contact * diagonal
    kw = dict(
        p_bot=config.p_bot,
        eps=eps,
        tau=tau,
        n_asm=config.n_asm,
        min_normal_z=config.support_min_normal_z,
    )
    static = [i for i, inst in enumerate(scene.instances) if inst.motion == Motion.STATIC]
    movers = [i for i in range(n) if i not in static]
    cap = config.delta_max * diagonal
    caps = [cap if (i in movers or config.cap_static) else np.inf for i in range(n)]
    dz = np.zeros((n, T))
    results: dict[int, list[Settled]] = {}
    # static pose locking: one pose, so one settling (on the ground and each other) serves every frame
    if static:
        bodies = _bodies(scene, clouds, static, 0, True, caps, dz)
        for i, res in zip(static, settle_frame(bodies, **kw)):
            dz[i] = res.dz
            results[i] = [res]
    offsets = np.zeros(n)
    if movers:
        target, lower, mover_results = _settle_movers(scene, clouds, static, movers, caps, dz, kw)
        if config.offset_movers:
            # a mover that never touches anything in the whole video is offset, not flying; by no more than
            # it could drop at any frame (settle_frame's room: to its support, and on a drop to the ground to
            # any surface under it, e.g. a block under the middle of a slab whose ends hang beside it)
            for i in movers:
                offsets[i] = max(0.0, min(r.room for r in mover_results[i]))
            if offsets.any():
                first = mover_results
                dz[movers] = -offsets[movers, None]
                target, lower, mover_results = _settle_movers(scene, clouds, static, movers, caps, dz, kw)
                for i in movers:  # report the gaps as they were found, before the offset
                    mover_results[i] = [dataclasses.replace(r, gap=f.gap) for r, f in zip(mover_results[i], first[i])]
        results.update(mover_results)
        for i in movers:
            contact = np.array([r.contact for r in mover_results[i]])
            z = scene.instances[i].poses[:, 2, 3]
            dz[i] = smooth_corrections(target[i], lower[i], config.smooth_lambda, z, contact)
    records = {
        inst.label: _record(inst.motion, dz[i], results[i], offsets[i]) for i, inst in enumerate(scene.instances)
    }
    # what stands on the ground at frame 0, where the exported model (and ovow verify) starts
    on_ground = {
        inst.label: results[i][0].support == "ground" and results[i][0].contact for i, inst in enumerate(scene.instances)
    }
    return dz, records, on_ground


def _settle_movers(scene: Scene, clouds, static: list[int], movers: list[int], caps, dz: np.ndarray, kw: dict):
    """Per-frame settling of the movers on the settled static objects: targets, lower bounds, results."""
    n, T = dz.shape
    target = np.zeros((n, T))
    lower = np.zeros((n, T))
    results: dict[int, list[Settled]] = {i: [] for i in movers}
    for t in progress(range(T), "assembly: contact per frame"):
        bodies = _bodies(scene, clouds, static, t, False, caps, dz) + _bodies(scene, clouds, movers, t, True, caps, dz)
        for i, res in zip(static + movers, settle_frame(bodies, **kw)):
            if res is not None:
                target[i, t], lower[i, t] = res.dz, res.lower
                results[i].append(res)
    return target, lower, results


def smooth_corrections(
    target: np.ndarray, lower: np.ndarray, lam: float, z: np.ndarray | None = None, contact: np.ndarray | None = None
) -> np.ndarray:
    """Per-frame corrections chosen so the corrected height is smooth in time while in contact.

    Solves ``min_x |x - target|^2 + lam |D2 (z + x)|^2  s.t.  x >= lower``, where D2 takes
    second differences over frames in contact only (frames in flight keep their tracked
    motion): a bound-constrained convex quadratic program with a banded Hessian. The
    per-frame rule of eq. 12 leaves an object resting on its support anywhere in the
    contact band [-eps, eps] frame by frame, which shows as jitter; the smoothing keeps it still.

    Parameters
    ----------
    target : (T,) float64, the per-frame corrections of eq. 12 (m)
    lower : (T,) float64, the smallest correction keeping penetration within eps at each frame (m)
    lam : weight of the second differences (frames^-2); 0 returns ``target``
    z : (T,) float64, the object's height before correction (m); default zeros (smooth the corrections)
    contact : (T,) bool, frames in contact with a support; default all
    """
    T = len(target)
    lb = np.minimum(lower, target)
    z = np.zeros(T) if z is None else np.asarray(z, np.float64)
    contact = np.ones(T, bool) if contact is None else np.asarray(contact, bool)
    rows = np.flatnonzero(contact[:-2] & contact[1:-1] & contact[2:]) if T >= 3 else np.zeros(0, int)
    if lam == 0 or len(rows) == 0:
        return np.maximum(target, lb)
    from scipy import sparse
    from scipy.optimize import lsq_linear
    from scipy.sparse.linalg import spsolve

    n = len(rows)
    D2 = sparse.csr_matrix(
        (np.tile([1.0, -2.0, 1.0], n), (np.repeat(np.arange(n), 3), (rows[:, None] + np.arange(3)).ravel())), shape=(n, T)
    )
    # normal equations of the objective: H x = f, H = I + lam D2^T D2 (banded, positive definite)
    H = (sparse.eye(T) + lam * (D2.T @ D2)).tocsc()
    f = target - lam * (D2.T @ (D2 @ z))
    # primal-dual active set (Hintermueller, Ito & Kunisch 2002): exact for this strictly
    # convex QP in a few banded solves (~1 ms at T = 108, where BVLS takes 15-600 ms
    # depending on BLAS threading); bounded least squares stays as the fallback
    fixed = target <= lb
    for _ in range(50):
        free = ~fixed
        x = np.where(fixed, lb, 0.0)
        if free.any():
            x[free] = spsolve(H[free][:, free], f[free] - H[free][:, fixed] @ lb[fixed])
        grad = H @ x - f
        leave = fixed & (grad < 0)  # the bound pushes the wrong way: release it
        enter = free & (x < lb)
        if not (leave.any() or enter.any()):
            return np.maximum(x, lb)
        fixed = (fixed | enter) & ~leave
    A = sparse.vstack([sparse.eye(T), np.sqrt(lam) * D2]).tocsr()
    b = np.concatenate([target, -np.sqrt(lam) * (D2 @ z)])
    sol = lsq_linear(A, b, bounds=(lb, np.full(T, np.inf)), method="trf", lsmr_tol="auto", tol=1e-12)
    return np.maximum(sol.x, lb)


def _record(motion: Motion, dz: np.ndarray, results: list[Settled], offset: float) -> dict:
    supports = Counter(r.support for r in results)
    gaps = np.array([r.gap for r in results])
    rec = {
        "motion": motion.value,
        "lift_m": float(max(0.0, dz.max())),
        "drop_m": float(max(0.0, -dz.min())),
        "support": supports.most_common(1)[0][0],
        "gap_before_m": float(gaps[0]),
    }
    if motion != Motion.STATIC:
        rec["offset_m"] = float(offset)
        rec["supports"] = dict(sorted(supports.items()))
        rec["frames_lifted"] = int((dz > 0).sum())
        rec["frames_dropped"] = int((dz < 0).sum())
    return rec
