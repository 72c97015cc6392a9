"""MuJoCo verification: drop the scene into the simulator and report whether it stays put.

The model is the one the MJCF exporter writes (:func:`ovow.export.mjcf.build_spec`), so
what is verified is what is exported: ground plane, every object with its collision
hulls and inertia from density, every object free (static ones too: a scene is
physically plausible only if nothing has to be nailed down; ``fix_static`` welds them
for comparison). The run starts at rest from the poses of one video frame.

Definitions (the paper reports both rates, Tab. 4, without numeric definitions):

- **simulation stability** (``stable``): during ``seconds`` of simulated time no
  object's centre of mass moves more than ``max_displacement`` (2 cm) and no object
  turns more than ``max_rotation_deg`` (10 deg), and MuJoCo raised no warning (a
  blow-up, e.g. BADQACC, resets the state silently and would hide the motion).
- **valid scene** (``valid``): at the start no object interpenetrates another object
  or the ground by more than ``contact_tol`` (0.5 % of the scene diagonal), and none
  floats: each is within ``contact_tol`` of the ground or another object. Distances
  are MuJoCo's signed distances between the collision geoms (``mj_geomDistance``).

MuJoCo counts warnings (BADQACC, contact buffer full, ...) for the whole model, not per
body, so they are reported once for the scene and make every object unstable.
Deformables (flex) are judged by the motion of their centre; MuJoCo gives no geom
distance for a flex, so their initial contact is not measured and never makes a scene invalid.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ovow.errors import OvowError, SimulationError
from ovow.physics.config import VerifyConfig, with_overrides
from ovow.scene import Motion, Scene

#: farthest gap (m) measured between geoms; a larger float gap is reported as this
GAP_CAP = 0.1


@dataclass(frozen=True)
class ObjectStability:
    """One object's row of the report (lengths in metres, angles in degrees)."""

    label: str
    body: str
    motion: str
    max_displacement: float
    final_displacement: float
    max_rotation: float | None
    """None for deformables (a flex has no single orientation)"""
    final_rotation: float | None
    penetration: float | None
    """initial penetration depth into the ground or another object (>= 0); None for deformables"""
    float_gap: float | None
    """initial gap to the nearest support (>= 0, at most GAP_CAP); None for deformables"""
    at_rest: bool
    stable: bool
    valid: bool


@dataclass(frozen=True)
class StabilityReport:
    """What :func:`verify` found; ``stable`` and ``valid`` are the paper's two scene metrics."""

    objects: tuple[ObjectStability, ...]
    stable: bool
    valid: bool
    frame: int
    seconds: float
    steps: int
    wall_s: float
    """wall-clock seconds of the stepping alone"""
    warnings: dict[str, int]
    fix_static: bool
    thresholds: dict = field(default_factory=dict)
    problems: tuple[str, ...] = ()
    """mesh problems that make the scene invalid (from :meth:`ovow.Scene.validate`)"""

    @property
    def realtime_factor(self) -> float:
        return self.seconds / self.wall_s if self.wall_s > 0 else float("inf")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["objects"] = [dataclasses.asdict(o) for o in self.objects]
        d["problems"] = list(self.problems)
        d["realtime_factor"] = self.realtime_factor
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"

    def table(self) -> str:
        """Human-readable table: one row per object, then the verdict."""

        def cm(x):
            return "-" if x is None else f"{100 * x:.2f}"

        def deg(x):
            return "-" if x is None else f"{x:.1f}"

        head = (
            f"{'object':<24} {'motion':<10} {'max cm':>7} {'end cm':>7} {'max deg':>7} {'end deg':>7} "
            f"{'pen cm':>7} {'gap cm':>7} {'rest':>4} {'ok':>4}"
        )
        lines = [head, "-" * len(head)]
        for o in self.objects:
            lines.append(
                f"{o.label[:24]:<24} {o.motion:<10} {cm(o.max_displacement):>7} {cm(o.final_displacement):>7} "
                f"{deg(o.max_rotation):>7} {deg(o.final_rotation):>7} {cm(o.penetration):>7} {cm(o.float_gap):>7} "
                f"{'yes' if o.at_rest else 'no':>4} {'yes' if o.stable and o.valid else 'NO':>4}"
            )
        t = self.thresholds
        lines.append(
            f"simulated {self.seconds:g} s from frame {self.frame} ({self.steps} steps, {self.wall_s:.2f} s wall, "
            f"{self.realtime_factor:.1f}x real time){', static objects welded' if self.fix_static else ''}"
        )
        if self.warnings:
            lines.append("MuJoCo warnings: " + ", ".join(f"{k} x{v}" for k, v in sorted(self.warnings.items())))
        lines += [f"problem: {p}" for p in self.problems]
        lines.append(
            f"simulation stability: {'STABLE' if self.stable else 'UNSTABLE'} "
            f"(stable = every object within {100 * t.get('max_displacement', 0):g} cm / {t.get('max_rotation_deg', 0):g} deg, no warnings)"
        )
        lines.append(
            f"valid scene: {'VALID' if self.valid else 'INVALID'} "
            f"(no penetration or floating beyond {100 * t.get('contact_tol_m', 0):.2f} cm)"
        )
        return "\n".join(lines)


def verify(
    scene: Scene,
    *,
    frame: int = 0,
    seconds: float = 2.0,
    fix_static: bool = False,
    collision="default",
    cache_dir=None,
    hulls: dict | None = None,
    video: str | Path | None = None,
    config: VerifyConfig | None = None,
    **overrides,
) -> StabilityReport:
    """Step the exported MuJoCo model of ``scene`` for ``seconds`` and report stability and validity.

    Parameters
    ----------
    scene : a scene, normally after :func:`ovow.physics.assemble.assemble` (ground z = 0)
    frame : video frame whose poses start the run (at rest); negative counts from the end
    seconds : simulated time (s)
    fix_static : weld static objects to the world (for comparison; default: all free)
    collision, cache_dir, hulls : as for :func:`ovow.export.mjcf.build_spec`
    video : optional ``.mp4`` path, or a folder for PNG frames, of the run rendered offscreen
    config : :class:`~ovow.physics.config.VerifyConfig`; ``overrides`` replace its fields
        (``verify(scene, max_displacement=0.01)``)
    """
    from ovow._mujoco import import_mujoco
    from ovow.export.mjcf import build_spec
    from ovow.physics.assemble import scene_diagonal

    config = with_overrides(config or VerifyConfig(), overrides)
    if not seconds > 0:
        raise OvowError(f"seconds must be > 0, got {seconds}")
    mujoco = import_mujoco(render=video is not None)
    spec, report = build_spec(
        scene, frame=frame, fix_static=fix_static, collision=collision, cache_dir=cache_dir, hulls=hulls
    )
    try:
        model = spec.compile()
    except ValueError as exc:
        raise SimulationError(f"MuJoCo could not compile the scene: {exc}; check the meshes with `ovow inspect`") from exc
    frame = report["frame"]
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, frame)
    data.qvel[:] = 0.0  # at rest: the question is whether the scene holds still by itself
    mujoco.mj_forward(model, data)

    names = report["names"]
    rigid = [inst for inst in scene.instances if inst.motion != Motion.DEFORMABLE]
    bids = np.array([model.body(names[inst.label]).id for inst in rigid], dtype=int)
    flexes = [
        (inst, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, report["deformables"][inst.label]["flex"]))
        for inst in scene.instances
        if inst.motion == Motion.DEFORMABLE
    ]
    contact_tol = config.contact_tol * scene_diagonal(scene)
    gaps = _initial_distances(mujoco, model, data, bids)

    com0 = data.xipos[bids].copy()
    quat0 = data.xquat[bids].copy()
    flex0 = [_flex_centre(model, data, fid) for _, fid in flexes]
    max_disp = np.zeros(len(bids))
    max_rot = np.zeros(len(bids))
    flex_max = np.zeros(len(flexes))
    steps = int(round(seconds / model.opt.timestep))
    recorder = _Recorder(mujoco, model, video, scene, data) if video is not None else None
    wall = 0.0
    for k in range(steps):
        t0 = time.perf_counter()
        mujoco.mj_step(model, data)
        max_disp = np.maximum(max_disp, np.linalg.norm(data.xipos[bids] - com0, axis=1))
        max_rot = np.maximum(max_rot, _angle(quat0, data.xquat[bids]))
        for j, (_, fid) in enumerate(flexes):
            flex_max[j] = max(flex_max[j], np.linalg.norm(_flex_centre(model, data, fid) - flex0[j]))
        wall += time.perf_counter() - t0
        if recorder is not None:
            recorder.maybe_capture(data, (k + 1) * model.opt.timestep)
    if recorder is not None:
        recorder.close()

    warnings = {
        name.removeprefix("mjWARN_"): int(data.warning[int(w)].number)
        for name, w in mujoco.mjtWarning.__members__.items()
        if name != "mjNWARNING" and data.warning[int(w)].number > 0
    }
    rows = []
    for k, inst in enumerate(rigid):
        b = int(bids[k])
        final_disp = float(np.linalg.norm(data.xipos[b] - com0[k]))
        final_rot = float(_angle(quat0[k : k + 1], data.xquat[b : b + 1])[0])
        lin, ang = _body_speed(mujoco, model, data, b)
        gap = gaps[k]
        rows.append(
            ObjectStability(
                label=inst.label,
                body=names[inst.label],
                motion=inst.motion.value,
                max_displacement=float(max_disp[k]),
                final_displacement=final_disp,
                max_rotation=float(max_rot[k]),
                final_rotation=final_rot,
                penetration=float(max(0.0, -gap)),
                float_gap=float(max(0.0, gap)),
                at_rest=bool(lin < config.rest_speed and ang < config.rest_angular_speed),
                stable=bool(max_disp[k] <= config.max_displacement and max_rot[k] <= config.max_rotation_deg and not warnings),
                valid=bool(abs(gap) <= contact_tol),
            )
        )
    for j, (inst, fid) in enumerate(flexes):
        final = float(np.linalg.norm(_flex_centre(model, data, fid) - flex0[j]))
        speed = float(np.linalg.norm(_flex_velocity(model, data, fid)))
        rows.append(
            ObjectStability(
                label=inst.label,
                body=names[inst.label],
                motion=inst.motion.value,
                max_displacement=float(flex_max[j]),
                final_displacement=final,
                max_rotation=None,
                final_rotation=None,
                penetration=None,
                float_gap=None,
                at_rest=speed < config.rest_speed,
                stable=bool(flex_max[j] <= config.max_displacement and not warnings),
                valid=True,
            )
        )
    order = {label: i for i, label in enumerate(scene.labels)}
    rows.sort(key=lambda r: order[r.label])
    problems = tuple(scene.validate())
    return StabilityReport(
        objects=tuple(rows),
        stable=all(r.stable for r in rows) and not warnings,
        valid=all(r.valid for r in rows) and not problems,
        frame=frame,
        seconds=steps * float(model.opt.timestep),
        steps=steps,
        wall_s=wall,
        warnings=warnings,
        fix_static=fix_static,
        thresholds={**dataclasses.asdict(config), "contact_tol_m": contact_tol},
        problems=problems,
    )


def _collision_geoms(model) -> np.ndarray:
    return np.flatnonzero((model.geom_contype != 0) | (model.geom_conaffinity != 0))


def _initial_distances(mujoco, model, data, bids: np.ndarray) -> np.ndarray:
    """(B,) smallest signed distance (m) from each body's collision geoms to the ground or another body.

    Negative is penetration. Bounding spheres skip pairs farther apart than :data:`GAP_CAP`.
    """
    geoms = _collision_geoms(model)
    owner = model.geom_bodyid[geoms]
    out = np.full(len(bids), GAP_CAP)
    for k, b in enumerate(bids):
        mine = geoms[owner == b]
        others = geoms[(owner != b) & np.isin(owner, np.append(bids, 0))]  # other objects and the world (ground)
        for g in mine:
            for h in others:
                r = model.geom_rbound[h]
                if r > 0:
                    centre_gap = np.linalg.norm(data.geom_xpos[g] - data.geom_xpos[h]) - model.geom_rbound[g] - r
                    if centre_gap > out[k]:
                        continue
                out[k] = min(out[k], mujoco.mj_geomDistance(model, data, int(g), int(h), GAP_CAP, None))
    return out


def _angle(q0: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(B,) rotation angle (deg) between unit quaternions q0 (B, 4) and q (B, 4)."""
    dot = np.abs(np.einsum("ij,ij->i", q0, q))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def _body_speed(mujoco, model, data, body: int) -> tuple[float, float]:
    """Linear (m/s, of the centre of mass) and angular (rad/s) speed of a body."""
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
    return float(np.linalg.norm(vel[3:])), float(np.linalg.norm(vel[:3]))


def _flex_centre(model, data, fid: int) -> np.ndarray:
    adr, n = model.flex_vertadr[fid], model.flex_vertnum[fid]
    return data.flexvert_xpos[adr : adr + n].mean(axis=0)


def _flex_velocity(model, data, fid: int) -> np.ndarray:
    """Mean velocity (m/s) of a flex's nodes (bodies with slide joints)."""
    adr, n = model.flex_nodeadr[fid], model.flex_nodenum[fid]
    nodes = model.flex_nodebodyid[adr : adr + n]
    vels = []
    for b in nodes:
        j, nj = model.body_dofadr[b], model.body_dofnum[b]
        if nj:
            vels.append(data.qvel[j : j + nj][:3])
    return np.mean(vels, axis=0) if vels else np.zeros(3)


class _Recorder:
    """Renders the run from the video camera at the scene's frame rate into an .mp4 or PNG frames."""

    def __init__(self, mujoco, model, path, scene: Scene, data):
        from ovow._mujoco import make_renderer

        self.mujoco = mujoco
        self.path = Path(path)
        self.dt = 1.0 / scene.fps
        self.next_t = 0.0
        self.width = min(scene.camera.width, model.vis.global_.offwidth)
        self.height = min(scene.camera.height, model.vis.global_.offheight)
        self.renderer = make_renderer(model, self.height, self.width)
        self.camera = model.camera("video").id
        self.frames: list[np.ndarray] = []
        self.maybe_capture(data, 0.0)  # the starting state is the first frame

    def maybe_capture(self, data, t: float) -> None:
        if t + 1e-9 >= self.next_t:
            self.renderer.update_scene(data, camera=self.camera)
            self.frames.append(self.renderer.render().copy())
            self.next_t += self.dt

    def close(self) -> None:
        from ovow.errors import require
        from ovow.io.atomic import atomic_dir, atomic_file

        self.renderer.close()
        cv2 = require("cv2", "writing the verification video", "opencv-python-headless")
        if self.path.suffix.lower() in (".mp4", ".avi", ".mov"):
            with atomic_file(self.path) as tmp:
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 1.0 / self.dt, (self.width, self.height))
                if not writer.isOpened():
                    raise OvowError(f"OpenCV cannot write {self.path.suffix} video here; give a folder for PNG frames instead")
                for img in self.frames:
                    writer.write(np.ascontiguousarray(img[:, :, ::-1]))
                writer.release()
        else:
            with atomic_dir(self.path) as tmp:
                for k, img in enumerate(self.frames):
                    cv2.imwrite(str(tmp / f"{k:06d}.png"), np.ascontiguousarray(img[:, :, ::-1]))
