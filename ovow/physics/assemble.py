"""Physics-grounded scene assembly (stage 4 of the paper, section 3.4).

1. Ground plane: N_plane RANSAC candidates from the scene cloud (or the objects' points),
   scored by above-plane ratio and contact proximity, sign from the camera-up prior
   (eq. 10); the whole scene (objects and cameras) is then moved so the plane is z = 0, +Z up.
2. Contact projection (eq. 11-12): each object's bottom set is lifted out of, or lowered
   onto (at most delta_max), its support, lowest objects first.
3. Inter-object support (eq. 13): an object within tau_contact of the upward surface of
   an already settled object rests on it (stacking); N_asm passes per frame.
4. Static objects are settled once (static pose locking keeps one pose); movers are
   settled per frame and their corrections smoothed over time under the constraint that
   no frame penetrates its support by more than eps, so no jitter is introduced.

What changed is recorded in ``scene.meta["assembly"]`` (``ovow inspect`` shows it).
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

from ovow.errors import AssemblyError
from ovow.physics.config import AssemblyConfig, with_overrides
from ovow.physics.contact import Body, ContactCloud, Settled, settle_frame
from ovow.physics.ground import alignment, apply_alignment, estimate_ground, hull_band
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
    diagonal = scene.diagonal
    if not diagonal > 0:
        raise AssemblyError("the scene's objects span no volume (diagonal 0); check the instance meshes and poses")
    clouds = [ContactCloud(inst.mesh, config.n_samples, config.seed + i) for i, inst in enumerate(scene.instances)]

    ground_info = {"source": "scene", "normal": scene.ground.normal.tolist(), "offset": scene.ground.offset}
    ground = scene.ground
    if config.ground == "auto":
        ground, found = _find_ground(scene, clouds, cloud, diagonal, config)
        ground_info.update(found, normal=ground.normal.tolist(), offset=ground.offset)
    T = alignment(ground)
    ground_info["tilt_deg"] = float(np.degrees(np.arccos(np.clip(ground.normal[2], -1.0, 1.0))))
    ground_info["align"] = T.tolist()
    aligned = apply_alignment(scene, T)

    dz, records = _settle(aligned, clouds, diagonal, config)
    instances = []
    for inst, shift in zip(aligned.instances, dz):
        poses = inst.poses.copy()
        poses[:, 2, 3] += shift
        instances.append(dataclasses.replace(inst, poses=poses))
    meta = thaw(scene.meta)
    meta["assembly"] = {
        "objects": records,
        "ground": ground_info,
        "diagonal_m": diagonal,
        "tolerances_m": {k: getattr(config, k) * diagonal for k in ("eps", "delta_max", "tau_contact")},
        "config": dataclasses.asdict(config),
    }
    return dataclasses.replace(aligned, instances=tuple(instances), meta=meta)


def _find_ground(scene: Scene, clouds: list[ContactCloud], cloud, diagonal: float, config: AssemblyConfig):
    """Ground of ``scene`` from ``cloud`` (or the objects' points at frame 0) and what was found."""
    points0 = []
    for inst, cc in zip(scene.instances, clouds):
        pts = cc.local(inst.local_vertices(0), rigid=inst.vertices is None).points
        points0.append(pts @ inst.poses[0, :3, :3].T + inst.poses[0, :3, 3])
    static = [p for p, inst in zip(points0, scene.instances) if inst.motion == Motion.STATIC]
    if cloud is None:
        search, source = hull_band(np.concatenate(points0), config.plane_threshold * diagonal), "objects"
    else:
        search = np.asarray(cloud, np.float64)
        if search.ndim != 2 or search.shape[1] != 3 or not np.isfinite(search).all():
            raise AssemblyError(f"cloud must be a finite (N, 3) array of world points, got shape {search.shape}")
        source = "cloud"
    ground, info = estimate_ground(search, static or points0, scene.camera, diagonal, config)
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
    kw = dict(p_bot=config.p_bot, eps=eps, tau=tau, n_asm=config.n_asm, min_normal_z=config.support_min_normal_z)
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
    if movers:
        target = np.zeros((n, T))
        lower = np.zeros((n, T))
        for i in movers:
            results[i] = []
        for t in progress(range(T), "assembly: contact per frame"):
            bodies = _bodies(scene, clouds, static, t, False, caps, dz) + _bodies(scene, clouds, movers, t, True, caps, dz)
            for i, res in zip(static + movers, settle_frame(bodies, **kw)):
                if i in movers:
                    target[i, t], lower[i, t] = res.dz, res.lower
                    results[i].append(res)
        for i in movers:
            dz[i] = smooth_corrections(target[i], lower[i], config.smooth_lambda)
    records = {scene.instances[i].label: _record(scene.instances[i].motion, dz[i], results[i]) for i in range(n)}
    return dz, records


def smooth_corrections(target: np.ndarray, lower: np.ndarray, lam: float) -> np.ndarray:
    """Per-frame corrections made smooth in time without penetrating.

    Solves ``min_x |x - target|^2 + lam |D2 x|^2  s.t.  x >= lower`` (D2: second
    differences), a bounded sparse least-squares problem.

    Parameters
    ----------
    target : (T,) float64, the per-frame corrections of eq. 12 (m)
    lower : (T,) float64, the smallest correction keeping penetration within eps at each frame (m)
    lam : weight of the second differences (frames^-2); 0 returns ``target``
    """
    T = len(target)
    if lam == 0 or T < 3:
        return np.maximum(target, lower)
    from scipy import sparse
    from scipy.optimize import lsq_linear

    D2 = sparse.diags([np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T))
    A = sparse.vstack([sparse.eye(T), np.sqrt(lam) * D2]).tocsr()
    b = np.concatenate([target, np.zeros(T - 2)])
    lb = np.minimum(lower, target)
    sol = lsq_linear(A, b, bounds=(lb, np.full(T, np.inf)), method="trf", lsmr_tol="auto", tol=1e-12)
    return np.maximum(sol.x, lb)


def _record(motion: Motion, dz: np.ndarray, results: list[Settled]) -> dict:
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
        rec["supports"] = dict(sorted(supports.items()))
        rec["frames_lifted"] = int((dz > 0).sum())
        rec["frames_dropped"] = int((dz < 0).sum())
    return rec
