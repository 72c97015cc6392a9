"""Video -> Scene: the reconstruction stages of the paper (sections 3.1-3.3) run in order.

``reconstruct`` reads the input once into memory (every later stage visits frames many
times), then runs:

1. **camera** (:mod:`ovow.recon.camera`): static detected, else keyframe RGB-D odometry;
2. **segment** (:mod:`ovow.recon.segment`): given masks, else planes + components + tracking;
   with a moving camera and no given masks, the camera is estimated again on the
   background with the moving instances left out;
3. per instance: **mesh** (watertight, :mod:`ovow.recon.mesh`) at its largest-mask frame,
   **track** (:mod:`ovow.recon.track`, eq. 6-9), **motion** class (:mod:`ovow.recon.motion`);
   static poses locked to the anchor (eq. 10), rigid movers fused again in their own frame,
   deformables tracked by :mod:`ovow.recon.deform`;
4. **lighting** from the background pixels;
5. **assemble** (:func:`ovow.physics.assemble.assemble`) onto a gravity-aligned ground,
   unless switched off.

Objects are meshed, tracked and classified ``ReconConfig.workers`` at a time, in threads.
Every stage's time goes to ``scene.meta["recon"]["timings"]`` (seconds; the per-object
stages mesh, track, motion and deform are summed over objects, so with two workers they can
add up to more than ``total``, the wall-clock time); what was dropped,
held or fallen back on goes to ``scene.meta["recon"]["warnings"]``. Results are cached by
content (:mod:`ovow.recon.cache`).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace

import numpy as np

from ovow.errors import InputError, OvowError, ReconstructionError
from ovow.io.sequence import Sequence, open_sequence
from ovow.progress import progress, stage
from ovow.recon.backends import default_backends, get_backend
from ovow.recon.cache import InputHasher, SceneCache, cache_root, jsonable, stage_key
from ovow.recon.camera import CameraConfig, CameraResult
from ovow.recon.geometry import transform
from ovow.recon.mesh import MeshConfig, seen_surface
from ovow.recon.motion import MotionConfig, measure_motion, rigid_fit_residual
from ovow.recon.overlap import resolve_overlaps
from ovow.recon.segment import Decomposition, SegmentConfig, Track
from ovow.recon.threads import open3d_single_threaded
from ovow.recon.track import TrackConfig, lock_static
from ovow.scene import Camera, Ground, Instance, Lighting, Mesh, Motion, Scene, invert_se3, rotation_angle_deg, thaw

log = logging.getLogger("ovow.recon")


@dataclass(frozen=True)
class ReconConfig:
    """Configuration of the whole reconstruction: one config per stage plus the backends.

    backends : ``((stage, name), ...)`` overriding the defaults (see ``ovow backends``)
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    backends: tuple[tuple[str, str], ...] = ()
    refuse_rigid: bool = True  #: fuse a rigid mover's mesh again over all frames with its tracked poses
    #: deg: a mover found deformable that turned this much is fused again too and classified on that mesh: its
    #: one-view mesh's unseen side came into view (suite 4d seed 9's dumbbell, 67 deg). A sponge pushed and
    #: squashed (1.8 deg, deformable seed 5) is seen from one side throughout: its verdict stands
    refuse_turned_deg: float = 20.0
    #: track a rigid mover again with the mesh fused over all frames, and keep those poses: the one-view mesh of
    #: a mug seen with its handle edge-on has the handle's loop filled, and as the handle turns into profile a
    #: wrong spin fits that blob better than the true turn (suite 4d seed 10, no masks: 156 deg off; tracked
    #: again, 0.85 deg; with the true masks that mug is not held either way, BENCHMARKS.md session 19)
    retrack_rigid: bool = True
    #: deg: ... unless the second track turns the object this much more than the first did (:func:`_turned_deg`:
    #: summed over frame-to-frame turns, spins about an axis of symmetry left out). A mug does not flip in a frame:
    #: with the true masks the second track of seed 10's mug turns 397 deg (steps up to 34 deg, its first frames
    #: flipped) where the first turns 144 and the truth 148 (without masks: first 403, second 246)
    retrack_max_extra_turn_deg: float = 90.0
    assemble: bool = True  #: hand the scene to physics assembly (stage 4)
    cloud_points: int = 60000  #: background points (world) handed to assembly for the ground search
    cache: bool = True  #: look up / store results in the stage-output cache
    cache_dir: str | None = None  #: cache folder; None = $OVOW_CACHE/recon or ~/.cache/ovow/recon
    #: objects meshed, tracked and classified at once, in threads (Open3D's ray casting and registration and
    #: NumPy release the GIL; the frames are shared read-only). Results do not depend on it
    workers: int = 2

    def backend_names(self) -> dict[str, str]:
        names = default_backends()
        for stage_name, name in self.backends:
            get_backend(stage_name, name)
            names[stage_name] = name
        return names

    def key_parts(self) -> dict:
        """What decides the result (the cache settings do not)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)
             if f.name not in ("cache", "cache_dir", "workers")}
        d["backends"] = self.backend_names()
        return d


_TIMINGS_LOCK = threading.Lock()


class _MemorySequence(Sequence):
    """The input's frames decoded once, shared read-only by every stage."""

    kind = "memory"

    def __init__(self, source: Sequence, colors, depths, masks):
        super().__init__(n_frames=len(colors), width=source.width, height=source.height, fps=source.fps, K=source.K,
                         source=source.source, has_depth=True, has_masks=masks is not None, notes=source.notes)
        self.input_kind = source.kind
        self._colors, self._depths, self._masks = colors, depths, masks

    def _read(self, j: int):
        return self._colors[j], self._depths[j], None if self._masks is None else self._masks[j], j / self.fps


def sensor_depth(seq: Sequence) -> Sequence:
    """The default depth backend: the input's own depth. RGB-only input needs a depth backend."""
    if not seq.has_depth:
        raise ReconstructionError(
            f"{seq.source} has no depth ({seq.kind} input): RGB-only reconstruction needs a monocular depth "
            "backend (--backend depth=vggt, GPU only, not available on CPU in this release); "
            "record RGB-D (a depth camera) or give an RGB-D folder with depth/"
        )
    return seq


def _load(seq: Sequence, hasher: InputHasher | None) -> tuple[_MemorySequence, list[str]]:
    """Decode every frame once, checking sizes and depth; returns the in-memory sequence and warnings."""
    T, H, W = len(seq), seq.height, seq.width
    if T == 0:
        raise InputError(f"{seq.source} has no frames")
    if seq.K is None:
        raise InputError(f"{seq.source} has no intrinsics; give --intrinsics fx,fy,cx,cy or a cam_K.txt")
    colors, depths, masks = [], [], [] if seq.has_masks else None
    empty, nonfinite = [], 0
    for frame in progress(seq, "reading frames", total=T):
        if frame.color.shape != (H, W, 3) or frame.depth is None or frame.depth.shape != (H, W):
            got = None if frame.depth is None else frame.depth.shape
            raise InputError(
                f"frame {frame.index} of {seq.source}: colour {frame.color.shape[:2]} and depth {got} must both be "
                f"{H}x{W} like the first frame; resize or re-export the frames at one size"
            )
        depth = frame.depth
        bad = ~np.isfinite(depth)
        if bad.any():  # readers promise none; arrays given directly may still carry them
            nonfinite += int(bad.sum())
            depth = np.where(bad, 0.0, depth).astype(np.float32)
        if not (depth > 0).any():
            empty.append(frame.index)
        colors.append(frame.color)
        depths.append(depth)
        if masks is not None:
            if frame.mask is None or frame.mask.shape != (H, W):
                raise InputError(f"frame {frame.index}: the instance mask must be {H}x{W}, got "
                                 f"{None if frame.mask is None else frame.mask.shape}")
            masks.append(frame.mask)
        if hasher is not None:
            hasher.frame(frame.color, depth, frame.mask)
    if len(empty) == T:
        raise ReconstructionError(
            f"{seq.source}: no frame has a valid depth reading (all zero or invalid); check the depth images and "
            "--depth-scale (metres per unit: 0.001 for millimetre PNGs)"
        )
    warnings = []
    if empty:
        warnings.append(f"{len(empty)} frame(s) have no valid depth ({empty[:10]}); objects count as unseen there")
    if nonfinite:
        warnings.append(f"{nonfinite} depth value(s) were NaN or infinite; treated as missing readings")
    return _MemorySequence(seq, colors, depths, masks), warnings


def _camera_stage(fn, seq, static_mask_fn, config: ReconConfig) -> CameraResult:
    out = fn(seq, static_mask_fn=static_mask_fn, config=config.camera)
    if isinstance(out, CameraResult):
        return out
    T = len(seq)
    return CameraResult(out, False, np.zeros(T), np.ones(T), [], [])


def _background_cloud(seq, camera: Camera, tracks: list[Track], n_points: int, seed: int) -> np.ndarray:
    """(N, 3) world points of the background (objects left out) from a few frames, for the ground search."""
    T = len(seq)
    frames = sorted({int(round(x)) for x in np.linspace(0, T - 1, min(3, T))})
    K = camera.K[0]
    pts = []
    for t in frames:
        depth = seq[t].depth
        keep = depth > 0
        for tr in tracks:
            keep &= ~tr.masks[t]
        rows, cols = np.nonzero(keep)
        z = depth[rows, cols]
        cam = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
        c2w = camera.camera_to_world(t)
        pts.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
    cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(cloud) > n_points:
        cloud = cloud[np.random.default_rng(seed).choice(len(cloud), n_points, replace=False)]
    return cloud


def _moving_tracks(seq, camera: Camera, tracks: list[Track], threshold: float = 0.02) -> list[Track]:
    """Instances whose world centroid travels more than ``threshold`` m (a first look, before tracking)."""
    moving = []
    K = camera.K[0]
    for tr in tracks:
        cents = []
        for t in np.flatnonzero(tr.areas > 0):
            depth = seq[int(t)].depth
            rows, cols = np.nonzero(tr.masks[t] & (depth > 0))
            if len(rows) < 10:
                continue
            z = depth[rows, cols]
            c = np.array([np.mean((cols - K[0, 2]) / K[0, 0] * z), np.mean((rows - K[1, 2]) / K[1, 1] * z), z.mean()])
            c2w = camera.camera_to_world(int(t))
            cents.append(c2w[:3, :3] @ c + c2w[:3, 3])
        if len(cents) > 1 and np.linalg.norm(np.ptp(np.asarray(cents), axis=0)) > threshold:
            moving.append(tr)
    return moving


def _support_for(track: Track, others: list[Track], seq, camera: Camera, support: Ground | None) -> Ground | None:
    """The plane an object rests on: the support, or for a stacked object a parallel plane at its own bottom.

    An object whose lowest points sit above another instance (that instance's points lie
    right below them) is stacked on it; filling it down to the table would push it into
    the object below.
    """
    if support is None:
        return None
    from scipy.spatial import cKDTree

    K = camera.K[0]

    def world_points(tr: Track, t: int) -> np.ndarray:
        depth = seq[t].depth
        rows, cols = np.nonzero(tr.masks[t] & (depth > 0))
        z = depth[rows, cols]
        cam = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
        c2w = camera.camera_to_world(t)
        return cam @ c2w[:3, :3].T + c2w[:3, 3]

    t = track.anchor
    pts = world_points(track, t)
    if len(pts) < 10:
        return support
    n = support.normal
    h = support.signed_distance(pts)
    bottom_h = float(np.percentile(h, 3))
    if bottom_h < 0.02:  # already on the support
        return support
    bottom = pts[h <= np.percentile(h, 10)]
    flat = bottom - np.outer(bottom @ n, n)
    for other in others:
        if other is track or not other.masks[t].any():
            continue
        op = world_points(other, t)
        below = op[support.signed_distance(op) < bottom_h + 0.01]
        if len(below) and (cKDTree(below - np.outer(below @ n, n)).query(flat, distance_upper_bound=0.02)[0]
                           < 0.02).mean() > 0.3:
            return Ground(n, support.offset - bottom_h)
    return support


#: a reconstructed surface of revolution (seed 10's vase, no masks) is round to a voxel or two and its two
#: equal moments of inertia 2.2 % apart, not within the bench's 1 % and 2 %; a mug's handle moves 5+ cm
_SYMMETRY_TOL = 0.03  #: share of the diagonal a turn about the axis may move the surface (95th percentile)
_SYMMETRY_MOMENT_TOL = 0.05


def _turned_deg(poses: np.ndarray, axis: np.ndarray | None) -> float:
    """deg: the sum of an object's frame-to-frame turns over ``poses`` (T, 4, 4), less their spin about ``axis``
    (object frame; None: no axis of symmetry), which moves nothing (a can, a dumbbell spun by ICP)."""
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]  # object-frame steps: the axis is the mesh's
    R = rel[:, :3, :3]
    if axis is not None:
        # swing-twist: the twist about the axis is the rotation whose quaternion keeps the axis part of R's
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
        along = (q[:, :3] @ axis)[:, None] * axis
        twist = np.concatenate([along, q[:, 3:]], axis=1)
        norm = np.linalg.norm(twist, axis=1, keepdims=True)
        twist = np.where(norm > 1e-12, twist / np.maximum(norm, 1e-12), [0.0, 0.0, 0.0, 1.0])
        R = (Rotation.from_quat(q) * Rotation.from_quat(twist).inv()).as_matrix()
    return float(np.sum(rotation_angle_deg(R))) if len(R) else 0.0


def _build_instance(tr: Track, seq, camera: Camera, support: Ground | None, fns: dict, config: ReconConfig,
                    timings: dict, ground: Ground | None = None, others: np.ndarray | None = None
                    ) -> tuple[Instance, dict]:
    """Mesh, track and classify one instance; returns it with its meta record.

    ``support`` is the plane the mesh is filled down to (for a stacked object, its own bottom);
    ``ground`` the scene's support plane, which a deformable object may touch but not sink into;
    ``others`` (T, H, W) bool the other instances' pixels (the mesh stage distrusts our pixels next to them).
    """
    masks, anchor = tr.masks, tr.anchor

    def timed(name, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            with _TIMINGS_LOCK:  # instances are built in parallel threads
                timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0

    mesh, pose_anchor = timed("mesh", fns["mesh"], seq, camera, masks, anchor, support=support, others=others,
                              config=config.mesh)
    result = timed("track", fns["track"], seq, camera, masks, mesh, anchor, pose_anchor, config=config.track)
    extent = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))

    def judged(model: Mesh, model_poses: np.ndarray):
        """The motion evidence of ``model`` posed at ``model_poses``, its rigid-fit residual included."""
        shape = timed("motion", rigid_fit_residual, seq, camera, masks, model.vertices, model.faces, model_poses,
                      config.motion)
        return timed("motion", measure_motion, model_poses, result.rmse, anchor=anchor, fitness=result.fitness,
                     extent=extent, vertices=model.vertices, shape_residual=shape, config=config.motion)

    evidence = judged(mesh, result.poses)
    motion = evidence.motion
    vertices = None
    poses = result.poses
    refused = None
    second_look = motion == Motion.DEFORMABLE and evidence.moved and evidence.rotation_deg >= config.refuse_turned_deg
    if (motion == Motion.RIGID or second_look) and config.refuse_rigid and len(seq) > 1:
        # the first mesh saw the mover from the anchor only; its tracked poses let every frame add a side
        try:
            mesh2, pose2 = timed("mesh", fns["mesh"], seq, camera, masks, anchor, support=support,
                                 poses_world=result.poses, others=others, config=config.mesh)
            refused = mesh2, result.poses @ (invert_se3(result.poses[anchor]) @ pose2)
        except ReconstructionError:
            if motion == Motion.RIGID:
                raise
        if refused is not None and second_look:
            # a turning rigid object's one-view mesh holds filled-in space the camera later sees through (a
            # dumbbell's, between its weights: suite 4d seed 9); the mesh of all views fits every frame
            # unless the object changed shape, which carves it where the frames disagree
            evidence2 = judged(*refused)
            if evidence2.motion == Motion.RIGID:
                motion, evidence = Motion.RIGID, evidence2
    if motion == Motion.STATIC:
        poses = lock_static(result.poses, anchor)
    elif motion == Motion.RIGID and refused is not None:
        mesh, poses = refused
        if config.retrack_rigid:
            second = timed("track", fns["track"], seq, camera, masks, mesh, anchor, poses[anchor], config=config.track)
            from ovow.surfaces import symmetry_axis

            axis = symmetry_axis(mesh.vertices, mesh.faces, tol=_SYMMETRY_TOL, moment_tol=_SYMMETRY_MOMENT_TOL)
            if _turned_deg(second.poses, axis) <= _turned_deg(poses, axis) + config.retrack_max_extra_turn_deg:
                result, poses = second, second.poses
                # the record describes the poses kept (the class stays: it was judged with the shape residual)
                kept = timed("motion", measure_motion, poses, result.rmse, anchor=anchor, fitness=result.fitness,
                             extent=extent, vertices=mesh.vertices, config=config.motion)
                evidence = replace(kept, motion=motion)
    elif motion == Motion.DEFORMABLE:
        from ovow.recon.deform import track_deformable

        # the first mesh was completed like a rigid object's (filled down to its support); a soft
        # template is only as thick as its seen side shows (MeshConfig.soft_template)
        mesh, pose_anchor = timed("mesh", fns["mesh"], seq, camera, masks, anchor, support=support, others=others,
                                  config=replace(config.mesh, soft_template=True))
        deformed = timed("deform", track_deformable, seq, camera, masks, mesh, anchor, pose_anchor, support=ground)
        poses, vertices = deformed.poses, deformed.vertices
    inst = Instance(tr.label, motion, mesh, poses, vertices=vertices, description=tr.description)
    record = {
        "anchor": anchor,
        "motion": str(motion),
        "translation_m": evidence.translation,
        "rotation_deg": evidence.rotation_deg,
        "rmse_m": evidence.rmse,
        "frames_seen": int((tr.areas > 0).sum()),
        "median_fitness": float(np.median(result.fitness[result.fitness > 0])) if (result.fitness > 0).any() else 0.0,
        "reregistered": len(result.reregistered),
        "vertices": int(len(mesh.vertices)),
    }
    return inst, record


def reconstruct(source, config: ReconConfig | None = None, *, intrinsics=None, depth_scale=None, masks=None,
                frames=None, backends: dict[str, str] | None = None, assemble: bool | None = None,
                cache: bool | None = None) -> Scene:
    """Reconstruct a :class:`~ovow.Scene` from an RGB-D video (or a single RGB-D frame).

    Parameters
    ----------
    source : path of an RGB-D folder / TUM folder / video, or an :class:`~ovow.io.sequence.Sequence`
    config : :class:`ReconConfig` (defaults: the paper's, section 4.1)
    intrinsics, depth_scale, masks, frames : passed to :func:`ovow.io.sequence.open_sequence`
    backends : ``{stage: name}`` overriding ``config.backends``
    assemble, cache : override ``config.assemble`` / ``config.cache``

    Returns
    -------
    Scene with one instance per object found (possibly none: then ``meta["recon"]["warnings"]``
    says so), camera per frame, ground, lighting; gravity aligned unless ``assemble=False``.

    Raises
    ------
    InputError : the input cannot be read as given
    ReconstructionError : the input has no usable depth (RGB-only, all depth invalid)
    """
    config = config or ReconConfig()
    changes = {}
    if backends:
        changes["backends"] = tuple(dict(config.backends, **backends).items())
    if assemble is not None:
        changes["assemble"] = bool(assemble)
    if cache is not None:
        changes["cache"] = bool(cache)
    config = replace(config, **changes)
    names = config.backend_names()
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    raw = open_sequence(source, intrinsics=intrinsics, depth_scale=depth_scale, masks=masks, frames=frames)
    raw = get_backend("depth", names["depth"]).load()(raw)
    store = SceneCache(cache_root(config.cache_dir) if config.cache else None)
    with stage("reading frames") as st:
        hasher = InputHasher(raw.K, raw.fps, raw.width, raw.height) if raw.K is not None and store.root else None
        seq, warnings = _load(raw, hasher)
    timings["read"] = st.seconds
    key_recon = stage_key(hasher.hexdigest(), {k: v for k, v in config.key_parts().items() if k != "assemble"}
                          ) if hasher else None
    key_final = stage_key(key_recon, "assembled") if key_recon and config.assemble else key_recon
    if key_final:
        hit = store.get("scene", key_final)
        if hit is not None:
            return hit.with_meta(recon={**thaw(hit.meta.get("recon", {})), "cache": "hit"})

    scene = store.get("scene", key_recon) if key_recon and key_recon != key_final else None
    if scene is None:
        scene, cloud = _run_stages(seq, config, names, warnings, timings)
        scene = scene.with_meta(recon={**thaw(scene.meta["recon"]), "cache_key": key_recon})
        if key_recon:
            store.put("scene", key_recon, scene)
    else:  # the masks are not cached: every valid pixel goes to the ground search (RANSAC finds the big plane)
        cloud = _background_cloud(seq, scene.camera, [], config.cloud_points, 0)
    if config.assemble:
        scene = _assemble(scene, cloud, timings)
        if key_final != key_recon:
            store.put("scene", key_final, scene)
    recon = thaw(scene.meta["recon"])
    recon["timings"] = {**recon.get("timings", {}), **timings, "total": time.perf_counter() - t_start}
    recon["seconds_per_frame"] = recon["timings"]["total"] / len(seq)
    recon["cache"] = "miss" if store.root else "off"
    return scene.with_meta(recon=recon)


@open3d_single_threaded()
def _assemble(scene: Scene, cloud: np.ndarray, timings: dict) -> Scene:
    """Stage 4 (physics-grounded assembly) when there is something to place."""
    if not scene.instances:
        recon = thaw(scene.meta["recon"])
        recon["warnings"] = [*recon.get("warnings", []), "assembly skipped: the scene has no instances"]
        return scene.with_meta(recon=recon)
    from ovow.physics.assemble import assemble

    with stage("assembly") as st:
        out = assemble(scene, cloud=cloud)
    timings["assemble"] = st.seconds
    return out


@open3d_single_threaded()  # Open3D's reductions in a fixed order: the same input, the same scene (see threads.py)
def _run_stages(seq: _MemorySequence, config: ReconConfig, names: dict[str, str], warnings: list[str],
                timings: dict) -> tuple[Scene, np.ndarray]:
    """Stages 1-3 and lighting; returns the scene (world = camera 0) and background points for assembly."""
    fns = {s: get_backend(s, names[s]).load() for s in ("camera", "segment", "mesh", "track", "lighting", "label")}
    T = len(seq)
    given = seq.has_masks
    static_fn = (lambda t: seq[t].mask == 0) if given else None
    with stage("camera") as st:
        cam = _camera_stage(fns["camera"], seq, static_fn, config)
    timings["camera"] = st.seconds
    with stage("segmentation") as st:
        dec = fns["segment"](seq, cam.camera, config.segment, labeller=fns["label"])
        if not isinstance(dec, Decomposition):
            dec = Decomposition(list(dec))
        if not cam.static and not given and dec.tracks:
            moving = _moving_tracks(seq, cam.camera, dec.tracks)
            if moving:
                # registered against the whole image, movers pull the camera along; redo it on the background
                keep_fn = lambda t: ~np.any([tr.masks[t] for tr in moving], axis=0)  # noqa: E731
                cam = _camera_stage(fns["camera"], seq, keep_fn, config)
    timings["segment"] = st.seconds
    camera = cam.camera
    support = dec.support.ground() if dec.support is not None else None
    if support is None:
        warnings.append("no support plane found; meshes are not filled down to a surface")
    instances, records = [], {}
    supports = [_support_for(tr, dec.tracks, seq, camera, support) for tr in dec.tracks]
    # found masks stray over contacts by a few pixels: the mesh stage distrusts a ring along the other
    # instances' masks (MeshConfig.boundary_ring_px). Given masks are taken as exact: with the suite's
    # true masks the ring only lost seen surface (suite 4d seeds 0-5: CD-L2 0.70 -> 0.82 cm^2)
    covered = None
    if not dec.given_masks:
        covered = np.zeros((T, seq.height, seq.width), np.uint8)  # how many instances claim each pixel
        for tr in dec.tracks:
            covered += tr.masks

    def build(job):
        tr, sup = job
        others = None if covered is None else covered > tr.masks
        try:
            inst, rec = _build_instance(tr, seq, camera, sup, fns, config, timings, ground=support, others=others)
        except ReconstructionError as exc:
            return exc
        # what the anchor saw of it, at the first frame: the overlap stage gives shared volume under it to it
        seen = seen_surface(seq, camera, tr.masks, tr.anchor, others=others, config=config.mesh)
        return inst, rec, transform(seen, inst.poses[0] @ invert_se3(inst.poses[tr.anchor]))

    with ThreadPoolExecutor(max(1, config.workers)) as pool:
        built = list(progress(pool.map(build, zip(dec.tracks, supports)), "objects", total=len(dec.tracks)))
    seen = {}
    for tr, sup, result in zip(dec.tracks, supports, built):  # in the tracks' order, whatever finished first
        if isinstance(result, ReconstructionError):
            warnings.append(f"{tr.label}: dropped, {result}")
            continue
        inst, rec, seen[tr.label] = result
        rec["stacked"] = sup is not support
        instances.append(inst)
        records[tr.label] = rec
    with stage("overlaps") as st:
        instances, overlap_notes = resolve_overlaps(instances, support, seen=seen)
    timings["overlaps"] = st.seconds
    if not instances:
        warnings.append("no objects found: the scene has zero instances (is anything standing on a visible "
                        "table or floor? is the depth valid?)")
    with stage("lighting") as st:
        background = np.ones((T, seq.height, seq.width), bool)
        for tr in dec.tracks:
            background &= ~tr.masks
        try:
            lighting = fns["lighting"](seq, camera, background, up=None if support is None else support.normal)
        except OvowError as exc:
            warnings.append(f"lighting: {exc}; default lighting used")
            lighting = Lighting()
    timings["lighting"] = st.seconds
    recon = {
        "source": seq.source,
        "input_kind": seq.input_kind,
        "n_frames": T,
        "size": [seq.width, seq.height],
        "backends": names,
        "camera": cam.report(),
        "segmentation": {
            "given_masks": dec.given_masks,
            "support": None if support is None else {"normal": support.normal.tolist(), "offset": support.offset},
            "planes": len(dec.planes),
            "dropped": dec.dropped,
        },
        "instances": records,
        "overlaps": overlap_notes,
        "warnings": [*seq.notes, *warnings],
        "timings": dict(timings),
        "config": jsonable(config.key_parts()),
    }
    cloud = _background_cloud(seq, camera, dec.tracks, config.cloud_points, config.segment.seed)
    return Scene(tuple(instances), camera, support or Ground(), lighting, fps=seq.fps, meta={"recon": recon}), cloud
