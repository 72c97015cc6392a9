"""The metrics of the paper (sec. 4.2) and of its validation set, for one scene against ground truth.

Every metric is computed in a frame that does not depend on the world each scene chose:
both scenes are mapped into **the camera frame of their own frame 0**
(:func:`in_camera0`), which is the same physical frame for a reconstruction and its
ground truth. A global rotation or translation of either world changes no score.

Definitions (keys of the dict :func:`evaluate` returns; units in :data:`METRICS`):

- ``scene_iou_aabb`` / ``scene_iou_obb``: volumetric IoU of the union of predicted boxes
  vs the union of ground-truth boxes (paper: "Scene-IoU"), mean over the evaluation
  frames. AABBs are gravity aligned: axis-aligned in camera-0 coordinates rotated so +Z
  is the *ground-truth* ground normal, for both scenes. OBBs are minimum-volume boxes
  (:func:`ovow.bench.boxes.oriented_box`). AABB IoU is exact, OBB IoU Monte-Carlo
  (standard error <= 0.0032 at the default 50 000 samples).
- ``object_iou``: per-object volumetric mesh IoU after Hungarian matching (paper:
  "Object-IoU"), mean over the evaluation frames, summed over matched pairs and divided
  by ``max(n_gt, n_pred)``: every unmatched object, on either side, counts 0.
- ``chamfer_l2`` (cm^2, mean over matched pairs) and ``fscore_1cm/2cm/5cm`` (unmatched
  count 0, like Object-IoU) of matched objects: each one's surface samples measured to the
  other's surface (:func:`~ovow.bench.shapes.chamfer_fscore`).
- ``rot_err_deg``: for rigid ground-truth objects, per frame, the geodesic angle between
  the predicted and true rotation *since frame 0* (``R(t) R(0)^T``), so it does not
  depend on the canonical frame a reconstructed mesh was built in, and the smallest over the
  true mesh's discrete symmetries (:func:`ovow.surfaces.symmetry_rotations`: a box
  turned by a half turn is not wrong); objects with a
  continuous rotational symmetry are left out (:func:`ovow.surfaces.symmetry_axis`,
  or ``gt.meta["symmetric"]``, a list of labels). ``trans_err_cm``: per frame, the
  distance between the predicted and true mesh centroids. Per object the median over
  frames (issue 6: "median over frames"; a short flip or a lost frame does not dominate),
  then the mean over objects.
- ``vertex_err_cm`` / ``vertex_err_p90_cm``: for deformable ground-truth objects, per
  frame, the distance of each true vertex to its predicted position (same vertex count
  and a deformable prediction) or to the predicted surface (otherwise); mean and 90th
  percentile over vertices and frames. ``deform_chamfer_l2`` (cm^2) over every frame,
  ``volume_change_err_pct``: mean over frames of ``|dV_pred(t) - dV_gt(t)|`` where
  ``dV(t) = V(t) / V(0) - 1`` (in %).
- ``motion_acc``: fraction of ground-truth objects matched to a prediction of their
  motion class (unmatched ones are wrong). ``count_err``: ``|n_pred - n_gt|``.
- ``pl``: 100 x normalised RGB MSE between the input frames and the reconstruction
  re-rendered from its own cameras, over the input object masks united with the pixels
  the reconstruction covers (:mod:`ovow.bench.photometric`). Without input frames the
  ground truth re-rendered by the same renderer is the target.

Per-object rows (``objects=``) also hold ``seen``: the share of the true surface any frame
sees (:func:`seen_fractions`), which tells a hidden object from a badly reconstructed one.

NaN marks a metric that does not apply (no rigid object for ``rot_err_deg``, ...).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ovow.bench.boxes import (
    aabb_of_points,
    aabb_union_iou,
    box_union_iou,
    gravity_frame,
    oriented_box,
    transform_box,
)
from ovow.bench.shapes import Solid, chamfer_fscore, solid_iou
from ovow.errors import OvowError
from ovow.scene import Ground, Instance, Motion, Scene, invert_se3, rotation_angle_deg
from ovow.surfaces import SurfaceSamples, nearest_surface_distance, raycasting_scene, symmetry_axis, symmetry_rotations

#: key -> (unit, True when higher is better, short column title); the order of the table
METRICS: dict[str, tuple[str, bool, str]] = {
    "scene_iou_aabb": ("", True, "IoU-AABB"),
    "scene_iou_obb": ("", True, "IoU-OBB"),
    "object_iou": ("", True, "Obj-IoU"),
    "chamfer_l2": ("cm^2", False, "CD-L2"),
    "fscore_1cm": ("", True, "F@1cm"),
    "fscore_2cm": ("", True, "F@2cm"),
    "fscore_5cm": ("", True, "F@5cm"),
    "rot_err_deg": ("deg", False, "Rot"),
    "trans_err_cm": ("cm", False, "Trans"),
    "vertex_err_cm": ("cm", False, "Vert"),
    "vertex_err_p90_cm": ("cm", False, "Vert90"),
    "deform_chamfer_l2": ("cm^2", False, "DefCD"),
    "volume_change_err_pct": ("%", False, "dVol"),
    "motion_acc": ("", True, "MotAcc"),
    "count_err": ("", False, "CntErr"),
    "pl": ("", False, "PL"),
}

CM2 = 1e4  # m^2 -> cm^2
#: F-score distance thresholds tau (m) of the keys fscore_1cm, fscore_2cm, fscore_5cm (issue 3)
FSCORE_THRESHOLDS = {"fscore_1cm": 0.01, "fscore_2cm": 0.02, "fscore_5cm": 0.05}


class BenchError(OvowError):
    """A scene cannot be scored against its ground truth as given."""


@dataclass(frozen=True)
class MetricsConfig:
    """Settings of the metrics; the defaults reproduce the paper's protocol where it gives one."""

    #: frames scored by the IoU, Chamfer and PL metrics, uniformly spread over the video
    #: (paper sec. 4.1: the single-image baselines are scored on 7 uniformly sampled frames)
    n_eval_frames: int = 7
    #: Monte-Carlo samples of the OBB Scene-IoU (standard error <= 0.5 sqrt(2 / n) = 0.0032, see boxes.py)
    obb_samples: int = 50_000
    #: stratified samples inside each object for the Object-IoU (error below 0.01, see shapes.py)
    iou_samples: int = 4000
    #: surface samples per object for Chamfer-L2 / F-score, each measured to the other mesh's surface
    #: (:func:`~ovow.bench.shapes.chamfer_fscore`: no sampling floor; the count only sets the noise)
    surface_samples: int = 10_000
    #: a matched pair with zero IoU still counts as matched when its centroids are this close (m)
    match_radius: float = 0.10
    #: rotational-symmetry test tolerance, fraction of the object's bounding-box diagonal
    symmetry_tol: float = 0.01
    #: PL images are rendered with their longer side at most this many pixels (speed)
    pl_max_side: int = 256
    #: surface samples per deformable object and frame for the per-frame Chamfer (scored on up to
    #: ``deform_max_frames`` frames: fewer than ``surface_samples``)
    deform_samples: int = 5000
    #: per-frame deformable metrics on at most this many frames, uniformly spread (speed)
    deform_max_frames: int = 27
    #: frames (uniformly spread) over which each true object's seen share of surface is counted
    seen_frames: int = 27
    #: m: a surface sample is seen when the camera's ray to it hits nothing nearer than this before it
    seen_tol: float = 0.001
    #: seed of every sampled quantity (metrics are deterministic)
    seed: int = 0


# --------------------------------------------------------------------------- frames


def in_camera0(scene: Scene) -> Scene:
    """The same scene with its world moved into the camera frame of frame 0.

    Every pose becomes ``world_to_camera[0] @ pose``; the camera and ground follow, so
    ``world_to_camera[0]`` becomes the identity.
    """
    T = scene.camera.world_to_camera[0]
    T_inv = invert_se3(T)
    instances = [dataclasses.replace(inst, poses=T @ inst.poses) for inst in scene.instances]
    camera = dataclasses.replace(scene.camera, world_to_camera=scene.camera.world_to_camera @ T_inv)
    normal = T[:3, :3] @ scene.ground.normal
    ground = Ground(normal, scene.ground.offset - float(normal @ T[:3, 3]))
    return dataclasses.replace(scene, instances=tuple(instances), camera=camera, ground=ground)


def eval_frames(n_frames: int, n_eval: int) -> np.ndarray:
    """Up to ``n_eval`` frame indices spread uniformly over ``0 .. n_frames - 1`` (first and last included)."""
    return np.unique(np.round(np.linspace(0, n_frames - 1, max(1, min(n_eval, n_frames)))).astype(int))


# --------------------------------------------------------------------------- per-object caches


class _Object:
    """What the metrics need of one instance, computed once (per frame for deformables)."""

    def __init__(self, inst: Instance, config: MetricsConfig):
        self.inst = inst
        self.config = config
        self.deforming = inst.vertices is not None
        self._solids: dict[int, Solid] = {}
        self._obbs: dict[int, Any] = {}
        self.samples = SurfaceSamples.build(
            inst.mesh.vertices, inst.mesh.faces, n=config.surface_samples, seed=config.seed
        )

    def _key(self, t: int) -> int:
        return t if self.deforming else -1

    def solid(self, t: int) -> Solid:
        key = self._key(t)
        if key not in self._solids:
            self._solids[key] = Solid.build(self.inst.local_vertices(t), self.inst.mesh.faces, self.config.iou_samples)
        return self._solids[key]

    def obb(self, t: int):
        """Minimum-volume box in the common frame at frame t (object-frame box moved by the pose)."""
        key = self._key(t)
        if key not in self._obbs:
            self._obbs[key] = oriented_box(self.inst.local_vertices(t))
        return transform_box(self._obbs[key], self.inst.poses[t])

    def centroid(self, t: int) -> np.ndarray:
        """(3,) centroid of the mesh volume at frame t (common frame)."""
        s = self.solid(t)
        local = s.inside.mean(axis=0) if len(s.inside) else self.inst.local_vertices(t).mean(axis=0)
        return self.inst.poses[t][:3, :3] @ local + self.inst.poses[t][:3, 3]

    def surface(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface samples, vertices and faces at frame t (common frame), as :func:`chamfer_fscore` takes them."""
        vertices = self.inst.world_vertices(t)
        return self.samples.points(vertices), vertices, self.inst.mesh.faces


def _symmetric_labels(gt: Scene, objects: list[_Object], tol: float) -> set[str]:
    declared = gt.meta.get("symmetric")
    if declared is not None:
        return {str(label) for label in declared}
    return {
        o.inst.label
        for o in objects
        if o.inst.motion == Motion.RIGID and symmetry_axis(o.inst.mesh.vertices, o.inst.mesh.faces, tol=tol) is not None
    }


# --------------------------------------------------------------------------- matching


def _state(instances, t: int) -> bytes:
    """A key that is equal for two frames in which these instances are placed and shaped alike."""
    return b"".join(i.poses[t].tobytes() + (b"" if i.vertices is None else i.vertices[t].tobytes()) for i in instances)


def _per_frame(frames: np.ndarray, key, compute) -> list:
    """``compute(t)`` for each frame, reusing the value of an earlier frame with the same ``key(t)``.

    Static scenes (and the static objects of 4D scenes) look the same in every frame, so
    most per-frame metrics are computed once.
    """
    cache: dict[bytes, object] = {}
    out = []
    for t in frames:
        k = key(int(t))
        if k not in cache:
            cache[k] = compute(int(t))
        out.append(cache[k])
    return out


def _iou_matrix(gts: list[_Object], preds: list[_Object], frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over frames of the pairwise IoU (n_gt, n_pred), and of the centroid distances (m)."""
    iou = np.zeros((len(gts), len(preds)))
    dist = np.zeros((len(gts), len(preds)))
    for i, g in enumerate(gts):
        for j, p in enumerate(preds):

            def pair(t: int, g=g, p=p) -> tuple[float, float]:
                lo = np.maximum(g.inst.world_vertices(t).min(axis=0), p.inst.world_vertices(t).min(axis=0))
                hi = np.minimum(g.inst.world_vertices(t).max(axis=0), p.inst.world_vertices(t).max(axis=0))
                value = solid_iou(g.solid(t), g.inst.poses[t], p.solid(t), p.inst.poses[t]) if (hi > lo).all() else 0.0
                return value, float(np.linalg.norm(g.centroid(t) - p.centroid(t)))

            values = _per_frame(frames, lambda t, g=g, p=p: _state([g.inst, p.inst], t), pair)
            iou[i, j], dist[i, j] = np.mean(values, axis=0)
    return iou, dist


def match(iou: np.ndarray, dist: np.ndarray, match_radius: float) -> list[tuple[int, int]]:
    """Hungarian matching of ground-truth rows to predicted columns.

    Maximises the summed IoU; among pairs of equal IoU (typically 0) the nearer
    centroids win. A pair with zero IoU and centroids farther than ``match_radius``
    (m) is no match.
    """
    from scipy.optimize import linear_sum_assignment

    if iou.size == 0:
        return []
    rows, cols = linear_sum_assignment(-iou + 1e-3 * dist)
    return [(int(i), int(j)) for i, j in zip(rows, cols) if iou[i, j] > 0 or dist[i, j] <= match_radius]


# --------------------------------------------------------------------------- evaluate


def evaluate(
    gt: Scene, pred: Scene, *, config: MetricsConfig | None = None, video=None, objects: list | None = None
) -> dict[str, float]:
    """Every metric of :data:`METRICS` for ``pred`` scored against ``gt`` (definitions: module docstring).

    Parameters
    ----------
    gt, pred : scenes with the same number of frames
    config : :class:`MetricsConfig` (defaults: the paper's protocol)
    video : the input sequence (an :class:`ovow.io.sequence.Sequence`, or anything whose
        ``video[t]`` has ``.color`` (H, W, 3) uint8 and ``.mask`` (H, W) int or None), the
        target of the photometric loss; None renders the ground truth as target
    objects : a list to fill with one dict per ground-truth object (its label, the matched
        prediction or None, their IoU, Chamfer-L2 in cm^2, F-score at 1 cm, motion classes and,
        for rigid objects, rotation and translation errors): which objects make a scene's
        means, which the means alone cannot say

    Returns
    -------
    dict key -> float, NaN where a metric does not apply
    """
    config = config or MetricsConfig()
    if not gt.instances:
        raise BenchError("the ground truth has no objects, so there is nothing to score against; check its gt/ bundle")
    if gt.n_frames != pred.n_frames:
        raise BenchError(
            f"the prediction has {pred.n_frames} frames and the ground truth {gt.n_frames}; "
            "score a reconstruction of the whole sequence (or cut the ground truth with the same frames)"
        )
    gt_c, pred_c = in_camera0(gt), in_camera0(pred)
    frames = eval_frames(gt.n_frames, config.n_eval_frames)
    gts = [_Object(inst, config) for inst in gt_c.instances]
    preds = [_Object(inst, config) for inst in pred_c.instances]
    n_gt, n_pred = len(gts), len(preds)
    n_max = max(n_gt, n_pred)
    out: dict[str, float] = {key: float("nan") for key in METRICS}

    # Scene-IoU, gravity-aligned AABB and OBB, per evaluation frame
    R_up = gravity_frame(gt_c.ground.normal)

    def scene_iou(t: int) -> tuple[float, float]:
        boxes_g = np.array([aabb_of_points(o.inst.world_vertices(t) @ R_up.T) for o in gts]).reshape(-1, 2, 3)
        boxes_p = np.array([aabb_of_points(o.inst.world_vertices(t) @ R_up.T) for o in preds]).reshape(-1, 2, 3)
        obb = box_union_iou([o.obb(t) for o in gts], [o.obb(t) for o in preds], n_samples=config.obb_samples,
                            seed=config.seed)
        return aabb_union_iou(boxes_g, boxes_p), obb

    out["scene_iou_aabb"], out["scene_iou_obb"] = (
        float(v) for v in np.mean(_per_frame(frames, lambda t: _state([o.inst for o in gts + preds], t), scene_iou), axis=0)
    )

    iou, dist = _iou_matrix(gts, preds, frames)
    pairs = match(iou, dist, config.match_radius)
    out["object_iou"] = float(sum(iou[i, j] for i, j in pairs) / n_max)
    out["count_err"] = float(abs(n_pred - n_gt))
    out["motion_acc"] = float(sum(gts[i].inst.motion == preds[j].inst.motion for i, j in pairs) / n_gt)

    # surface accuracy of matched pairs; unmatched objects have F-score 0
    thresholds = tuple(FSCORE_THRESHOLDS.values())
    chamfers, fscores = [], np.zeros(len(thresholds))
    rows = {i: {"label": g.inst.label, "motion": g.inst.motion.value, "match": None} for i, g in enumerate(gts)}
    for i, j in pairs:
        per_frame = _per_frame(
            frames,
            lambda t, i=i, j=j: _state([gts[i].inst, preds[j].inst], t),
            lambda t, i=i, j=j: chamfer_fscore(preds[j].surface(t), gts[i].surface(t), thresholds),
        )
        chamfers.append(np.mean([c for c, _ in per_frame]))
        fscores += np.mean([f for _, f in per_frame], axis=0)
        rows[i].update(match=preds[j].inst.label, pred_motion=preds[j].inst.motion.value, iou=float(iou[i, j]),
                       chamfer_l2=float(chamfers[-1] * CM2), fscore_1cm=float(np.mean([f[0] for _, f in per_frame])))
    if chamfers:
        out["chamfer_l2"] = float(np.mean(chamfers) * CM2)
    out.update({key: float(value) for key, value in zip(FSCORE_THRESHOLDS, fscores / n_max)})

    out.update(_pose_errors(gt, gts, preds, pairs, config, rows))
    if objects is not None:
        for i, seen in enumerate(seen_fractions(gt_c, gts, config)):
            rows[i]["seen"] = seen
        objects.extend(rows[i] for i in range(n_gt))
    out.update(_deformable_errors(gts, preds, pairs, config))
    out["pl"] = _photometric(gt_c, pred, frames, video, config)
    return out


def seen_fractions(gt: Scene, objects: list[_Object], config: MetricsConfig) -> list[float]:
    """Per true object, the share of its surface samples the camera sees in at least one frame.

    A sample is seen at frame t when it projects into the image in front of the camera and
    the ray from the camera centre to it meets no surface of any object more than
    ``seen_tol`` before it (itself included: the far side of an object is not seen). What
    no frame sees no depth-based method can measure: this tells an object that was
    reconstructed badly from one that was hidden (per-object rows only, no scene mean).
    """
    from ovow.recon.geometry import project, transform

    cam = gt.camera
    seen = [np.zeros(len(o.samples.faces), bool) for o in objects]
    for t in eval_frames(gt.n_frames, config.seen_frames):
        t = int(t)
        surfaces = [o.surface(t) for o in objects]
        o3d, scene = raycasting_scene(((v, f) for _, v, f in surfaces), "the seen share of the ground truth (ovow.bench)")
        origin = cam.camera_to_world(t)[:3, 3]
        for (points, _, _), mask in zip(surfaces, seen):
            rows, cols, z = project(transform(points, cam.world_to_camera[t]), cam.K[t])
            inside = (z > 0) & (rows >= 0) & (rows < cam.height) & (cols >= 0) & (cols < cam.width)
            ray = points - origin
            dist = np.linalg.norm(ray, axis=1)
            rays = np.hstack([np.broadcast_to(origin, ray.shape), ray / np.maximum(dist, 1e-12)[:, None]])
            hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            mask |= inside & (hit >= dist - config.seen_tol)
    return [float(m.mean()) for m in seen]


def _pose_errors(gt: Scene, gts, preds, pairs, config: MetricsConfig, rows: dict) -> dict[str, float]:
    """Rotation (deg, since frame 0) and centroid translation (cm) errors of rigid ground-truth objects.

    Each object's errors also go into its row of ``rows`` (ground-truth index -> dict).
    """
    rigid = [(i, j) for i, j in pairs if gts[i].inst.motion == Motion.RIGID]
    if not rigid:
        return {}
    symmetric = _symmetric_labels(gt, [gts[i] for i, _ in rigid], config.symmetry_tol)
    rot, trans = [], []
    T = gt.n_frames
    for i, j in rigid:
        g, p = gts[i], preds[j]
        if g.inst.label not in symmetric:
            # every pose the true mesh looks the same in is as true as the one it was posed in
            G = g.inst.poses[:, :3, :3]
            S = symmetry_rotations(g.inst.mesh.vertices, g.inst.mesh.faces, tol=config.symmetry_tol)
            Rg = np.einsum("tij,sjk,kl->stil", G, S, G[0].T)  # (S, T, 3, 3)
            Rp = p.inst.poses[:, :3, :3] @ p.inst.poses[0, :3, :3].T
            rot.append(np.median(rotation_angle_deg(Rp[None] @ np.swapaxes(Rg, -1, -2)).min(axis=0)))
            rows[i]["rot_err_deg"] = float(rot[-1])
        trans.append(np.median([np.linalg.norm(p.centroid(t) - g.centroid(t)) for t in range(T)]))
        rows[i]["trans_err_cm"] = float(trans[-1] * 100.0)
    return {
        "rot_err_deg": float(np.mean(rot)) if rot else float("nan"),
        "trans_err_cm": float(np.mean(trans) * 100.0),
    }


def _signed_volumes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) volumes of one topology (faces (F, 3)) over vertices (T, V, 3)."""
    tri = vertices[:, faces]  # (T, F, 3, 3)
    return np.einsum("tfi,tfi->tf", tri[:, :, 0], np.cross(tri[:, :, 1], tri[:, :, 2])).sum(axis=1) / 6.0


def _deformable_errors(gts, preds, pairs, config: MetricsConfig) -> dict[str, float]:
    """Per-vertex error, per-frame Chamfer and volume-change error of deformable ground-truth objects."""
    deform = [(i, j) for i, j in pairs if gts[i].inst.motion == Motion.DEFORMABLE]
    if not deform:
        return {}
    errors, chamfers, dvol = [], [], []
    for i, j in deform:
        g, p = gts[i].inst, preds[j].inst
        T = g.n_frames
        frames = eval_frames(T, config.deform_max_frames)
        same_topology = p.vertices is not None and p.mesh.vertices.shape == g.mesh.vertices.shape
        gs = SurfaceSamples.build(g.mesh.vertices, g.mesh.faces, n=config.deform_samples, seed=config.seed)
        ps = SurfaceSamples.build(p.mesh.vertices, p.mesh.faces, n=config.deform_samples, seed=config.seed)
        for t in frames:
            vg, vp = g.world_vertices(t), p.world_vertices(t)
            if same_topology:
                errors.append(np.linalg.norm(vp - vg, axis=1))
            else:
                errors.append(nearest_surface_distance(vp, p.mesh.faces, vg))
            chamfers.append(chamfer_fscore((ps.points(vp), vp, p.mesh.faces), (gs.points(vg), vg, g.mesh.faces), ())[0])
        vol_g = _signed_volumes(np.stack([g.local_vertices(t) for t in range(T)]), g.mesh.faces)
        vol_p = _signed_volumes(np.stack([p.local_vertices(t) for t in range(T)]), p.mesh.faces)  # every frame: cheap
        dvol.append(np.abs((vol_p / vol_p[0] - 1.0) - (vol_g / vol_g[0] - 1.0)))
    err = np.concatenate(errors)
    return {
        "vertex_err_cm": float(err.mean() * 100.0),
        "vertex_err_p90_cm": float(np.percentile(err, 90) * 100.0),
        "deform_chamfer_l2": float(np.mean(chamfers) * CM2),
        "volume_change_err_pct": float(np.mean(np.concatenate(dvol)) * 100.0),
    }


def _photometric(gt_c: Scene, pred: Scene, frames: np.ndarray, video, config: MetricsConfig) -> float:
    """PL over the evaluation frames (see :mod:`ovow.bench.photometric`)."""
    from ovow.bench.photometric import photometric_loss, render

    cam = gt_c.camera
    scale = min(1.0, config.pl_max_side / max(cam.width, cam.height))
    if (pred.camera.width, pred.camera.height) != (cam.width, cam.height):
        raise BenchError(
            f"the prediction's camera is {pred.camera.width}x{pred.camera.height} and the input "
            f"{cam.width}x{cam.height}; PL compares images of the input size"
        )

    def key(scene: Scene):
        camera = scene.camera
        return lambda t: _state(scene.instances, t) + camera.world_to_camera[t].tobytes() + camera.K[t].tobytes()

    pred_images = _per_frame(frames, key(pred), lambda t: render(pred, t, scale=scale))
    gt_images = _per_frame(frames, key(gt_c), lambda t: render(gt_c, t, scale=scale)) if video is None else None
    rendered, targets, masks = [], [], []
    for k, t in enumerate(frames):
        color, ids, _ = pred_images[k]
        if gt_images is not None:
            target, gt_ids, _ = gt_images[k]
            object_mask = gt_ids > 0
        else:
            import cv2

            frame = video[int(t)]
            size = (color.shape[1], color.shape[0])
            target = cv2.resize(np.asarray(frame.color), size, interpolation=cv2.INTER_AREA)
            if frame.mask is not None:
                object_mask = cv2.resize(np.asarray(frame.mask, np.int32), size, interpolation=cv2.INTER_NEAREST) > 0
            else:
                object_mask = render(gt_c, int(t), scale=scale)[1] > 0
        rendered.append(color)
        targets.append(target)
        masks.append(object_mask | (ids > 0))
    return photometric_loss(np.stack(rendered), np.stack(targets), np.stack(masks))
