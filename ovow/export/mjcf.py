"""MJCF export: ``OUT/scene.xml`` with its assets in ``OUT/assets/``, built with ``mujoco.MjSpec``.

The spec that :func:`build_spec` returns is the one :func:`to_mjcf` writes and the one
``ovow.physics.verify`` compiles, so what is verified is what is exported.

Layout of the model:

- a ground plane (the scene's ``Ground``; z = 0 after assembly) and a key light;
- one body per instance, named by its sanitised label, whose frame is the object
  frame (``data.xpos`` / ``data.xquat`` are the instance pose); a free joint on each
  (static in the video does not mean immovable), welded instead for static instances
  with ``fix_static``; deformables are a flex under a mocap body (see :mod:`ovow.export.flex`);
- mass, centre of mass and full inertia set on the body from
  :func:`ovow.export.inertia.mass_properties`, with ``inertiafromgeom="false"`` so no
  geom adds mass: the visual mesh (group 2, no contacts, density 0) and the convex
  collision hulls (group 3), which may overlap, are geometry only;
- a mocap body ``ovow_camera`` holding the video camera ``video``;
- one keyframe ``frame_NNNN`` per video frame: ``qpos`` gives that frame's poses,
  ``qvel`` comes from central differences of the poses, ``mpos`` / ``mquat`` place the
  camera and the deformables, ``time`` is ``t / fps``.

``MjSpec.to_xml`` writes numbers with 6 significant digits; poses, keyframes and
inertials are rewritten at full float64 precision afterwards so the file reproduces
the video's poses to ~1e-12 m, not 1e-6 relative.
"""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ovow.errors import ExportError
from ovow.export.flex import FlexConfig
from ovow.scene import Motion, Scene

#: folder (relative to OUT) of the mesh and texture files
ASSET_DIR = "assets"
#: sidecar with the exact per-frame vertices of deformables
DEFORMATION_FILE = "deformation.npz"
CAMERA_BODY = "ovow_camera"
GROUND = "ground"


@dataclass(frozen=True)
class MjcfConfig:
    """Simulation options written into ``scene.xml``."""

    #: s; MuJoCo's default, stable for the flex defaults
    timestep: float = 0.002
    #: integrator for rigid-only scenes; scenes with a deformable use "discrete" (flex elasticity needs it)
    integrator: str = "implicitfast"
    #: m, half-size of the rendered ground plane; 0 picks max(2, 2 x scene diagonal)
    ground_size: float = 0.0
    #: geom group of the visual meshes (MuJoCo's viewer shows 0-2 by default)
    visual_group: int = 2
    #: geom group of the collision hulls (hidden by default in the viewer)
    collision_group: int = 3
    #: deformable (flex) settings
    flex: FlexConfig = field(default_factory=FlexConfig)


# --------------------------------------------------------------------------- helpers


def _num(x) -> str:
    """Shortest text that reads back as the same float64."""
    return repr(float(x) + 0.0)


def _vec(values) -> str:
    return " ".join(_num(v) for v in np.ravel(values))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) of rotations (..., 3, 3), w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def _velocities(poses: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Free-joint velocities per frame by central differences (one-sided at the ends).

    Returns linear velocity (T, 3) in world and angular velocity (T, 3) in the body
    frame, as MuJoCo's free joint ``qvel`` holds them.
    """
    from scipy.spatial.transform import Rotation

    T = len(poses)
    lin = np.zeros((T, 3))
    ang = np.zeros((T, 3))
    if T < 2:
        return lin, ang
    dt = 1.0 / fps
    lin[:] = np.gradient(poses[:, :3, 3], dt, axis=0)
    R = poses[:, :3, :3]
    # body-frame rotation vector between consecutive frames; the rotation axis is the same
    # in frames t and t+1, so forward and backward steps average without re-expressing
    step = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() / dt
    ang[0], ang[-1] = step[0], step[-1]
    ang[1:-1] = 0.5 * (step[:-1] + step[1:])
    return lin, ang


def _obj_bytes(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None, face_uv: np.ndarray | None = None
) -> bytes:
    """Wavefront OBJ text at full float64 precision (MuJoCo reads ``v`` / ``vt`` / ``f``).

    ``uv`` (K, 2) texture coordinates, one per vertex, or indexed per face corner by
    ``face_uv`` (F, 3) when given.
    """
    # Python floats print as their shortest exact repr; map/format keeps this fast for scans
    lines = list(map("v {!r} {!r} {!r}".format, *np.asarray(vertices, dtype=np.float64).T.tolist()))
    one = (np.asarray(faces, dtype=np.int64) + 1).T.tolist()
    if uv is None:
        lines += map("f {} {} {}".format, *one)
    else:
        lines += map("vt {!r} {!r}".format, *np.asarray(uv, dtype=np.float64).T.tolist())
        if face_uv is None:
            lines += map("f {0}/{0} {1}/{1} {2}/{2}".format, *one)
        else:
            tex = (np.asarray(face_uv, dtype=np.int64) + 1).T.tolist()
            lines += map("f {}/{} {}/{} {}/{}".format, one[0], tex[0], one[1], tex[1], one[2], tex[2])
    return ("\n".join(lines) + "\n").encode("ascii")


#: texels per side of one palette cell (several, so texture filtering does not blend neighbours)
PALETTE_CELL = 4
#: most colours in a palette texture; more are quantised to 4 bits per channel (4096 colours)
PALETTE_MAX = 4096


def _palette_texture(mesh) -> tuple[bytes, np.ndarray, np.ndarray]:
    """Vertex colours as a texture MuJoCo can show: one flat colour per face, from a palette image.

    MuJoCo has no per-vertex colours. Each face gets the mean colour of its corners,
    the distinct face colours become cells of a PNG, and every corner of a face points
    at its cell's centre. Returns PNG bytes, uv (K, 2) in OBJ convention (v up) and
    per-face uv indices (F, 3).
    """
    import cv2

    face_rgb = np.round(mesh.vertex_colors[mesh.faces, :3].astype(np.float64).mean(axis=1)).astype(np.uint8)
    palette, index = np.unique(face_rgb, axis=0, return_inverse=True)
    if len(palette) > PALETTE_MAX:
        face_rgb = (face_rgb & 0xF0) | 0x08
        palette, index = np.unique(face_rgb, axis=0, return_inverse=True)
    cols = int(np.ceil(np.sqrt(len(palette))))
    rows = int(np.ceil(len(palette) / cols))
    image = np.zeros((rows * PALETTE_CELL, cols * PALETTE_CELL, 3), dtype=np.uint8)
    k = np.arange(len(palette))
    r, c = k // cols, k % cols
    for dy in range(PALETTE_CELL):
        for dx in range(PALETTE_CELL):
            image[r * PALETTE_CELL + dy, c * PALETTE_CELL + dx] = palette
    u = (c + 0.5) / cols
    v = 1.0 - (r + 0.5) / rows  # OBJ's v runs up the image; MuJoCo flips it back when loading
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ExportError("OpenCV could not encode the palette texture as PNG")
    face_uv = np.repeat(index.reshape(-1, 1), 3, axis=1)
    return png.tobytes(), np.stack([u, v], axis=1), face_uv


def _extent(scene: Scene) -> float:
    """Diagonal (m) of a box holding every object over the video, from transformed mesh boxes (cheap)."""
    corners = []
    for inst in scene.instances:
        local = inst.mesh.vertices if inst.vertices is None else inst.vertices.reshape(-1, 3)
        lo, hi = local.min(axis=0), local.max(axis=0)
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        corners.append(np.einsum("tij,kj->tki", inst.poses[:, :3, :3], box).reshape(-1, 3) + np.repeat(inst.poses[:, :3, 3], 8, axis=0))
    if not corners:
        return 0.0
    pts = np.concatenate(corners)
    return float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))


def _asset(assets: dict[str, bytes], data: bytes, ext: str) -> str:
    """Store ``data`` under a content-hashed file name and return that name."""
    name = f"{hashlib.sha256(data).hexdigest()[:20]}.{ext}"
    assets[name] = data
    return name


def _z_to(normal: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion turning +Z onto ``normal``."""
    from scipy.spatial.transform import Rotation

    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, normal)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0]) if normal[2] > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    angle = np.arctan2(s, float(z @ normal))
    return Rotation.from_rotvec(axis / s * angle).as_quat(scalar_first=True)


def _camera_poses(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera (looks down -Z, +Y up) positions (T, 3) and quaternions (T, 4) in world."""
    from ovow.scene import invert_se3

    c2w = invert_se3(scene.camera.world_to_camera)
    R = c2w[:, :3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenCV (+Y down, +Z forward) to MuJoCo
    return c2w[:, :3, 3].copy(), _quat_wxyz(R)


def _add_rigid(spec, inst, name: str, frame: int, hull_set, material, rgba, assets, config: MjcfConfig, *, welded: bool):
    """One body for a rigid or static instance: explicit inertial, visual mesh, collision hulls."""
    import mujoco

    from ovow.export.inertia import mass_properties
    from ovow.export.materials import texture_png

    pose = inst.poses[frame]
    props = mass_properties(inst)
    body = spec.worldbody.add_body(name=name, pos=pose[:3, 3].tolist(), quat=_quat_wxyz(pose[:3, :3]).tolist())
    body.explicitinertial = True
    body.mass = props.mass
    body.ipos = props.com.tolist()
    tensor = props.inertia
    body.fullinertia = [tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1], tensor[0, 2], tensor[1, 2]]
    if not welded:
        body.add_freejoint(name=f"{name}_free")
    mesh = inst.mesh
    uv = face_uv = png = None
    if mesh.texture is not None:
        png, uv = texture_png(mesh), mesh.uv
    elif mesh.vertex_colors is not None and np.ptp(mesh.vertex_colors, axis=0).any():
        png, uv, face_uv = _palette_texture(mesh)
    if png is not None:
        tex = spec.add_texture(name=f"{name}_texture", type=mujoco.mjtTexture.mjTEXTURE_2D, file=_asset(assets, png, "png"))
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
        material.rgba = [1.0, 1.0, 1.0, float(rgba[3])]
    visual = spec.add_mesh(name=f"{name}_visual", file=_asset(assets, _obj_bytes(mesh.vertices, mesh.faces, uv, face_uv), "obj"))
    # shell inertia: MuJoCo never fails on a thin visual mesh ("mesh volume is too small")
    visual.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    body.add_geom(
        name=f"{name}_visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=visual.name,
        material=material.name,
        group=config.visual_group,
        contype=0,
        conaffinity=0,
        density=0,
    )
    for k, (hv, hf) in enumerate(hull_set.hulls):
        hull = spec.add_mesh(name=f"{name}_hull_{k:03d}", file=_asset(assets, _obj_bytes(hv, hf), "obj"))
        hull.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        body.add_geom(
            name=f"{name}_collision_{k:03d}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=hull.name,
            group=config.collision_group,
            friction=[inst.friction, 0.005, 0.0001],
            rgba=[*rgba[:3], 0.5],
            density=0,
        )
    return props


def _add_deformable(spec, inst, name: str, frame: int, points, tets, material, config: MjcfConfig) -> None:
    """A mocap body at the instance pose holding the instance's flex (see :mod:`ovow.export.flex`)."""
    from ovow.export.flex import add_flex

    pose = inst.poses[frame]
    body = spec.worldbody.add_body(name=name, mocap=True, pos=pose[:3, 3].tolist(), quat=_quat_wxyz(pose[:3, :3]).tolist())
    flex = add_flex(spec, body, name, inst, points, tets, config.flex)
    flex.material = material.name


# --------------------------------------------------------------------------- spec


def body_names(scene: Scene) -> dict[str, str]:
    """``{label: MuJoCo body name}``: the sanitised label, kept clear of ovow's own names."""
    from ovow.export.names import unique_safe_names

    reserved = {GROUND, CAMERA_BODY, "world"}
    return {label: (f"{n}_obj" if n in reserved else n) for label, n in unique_safe_names(scene.labels).items()}


def build_spec(
    scene: Scene,
    *,
    frame: int = 0,
    fix_static: bool = False,
    collision="default",
    cache_dir=None,
    hulls: dict | None = None,
    config: MjcfConfig | None = None,
):
    """The MuJoCo model of ``scene`` as an ``mujoco.MjSpec`` (assets in ``spec.assets``) and a report.

    Parameters
    ----------
    scene : the scene; poses (T, 4, 4) object-to-world, metres
    frame : video frame whose state is the model's default state (``qpos0``); negative counts from the end
    fix_static : weld static instances to the world instead of giving them free joints
    collision : preset name or :class:`ovow.export.collision.CollisionPreset` for the hulls
    cache_dir : hull / tetrahedra cache: None for the default (``~/.cache/ovow``), False for none, or a folder
    hulls : precomputed ``{label: HullSet}`` (skips the decomposition)
    config : :class:`MjcfConfig`

    Returns
    -------
    spec : ``mujoco.MjSpec``, ready for ``spec.compile()`` (meshes come from ``spec.assets``)
    report : dict: ``names`` {label: body name}, ``frame``, ``keyframes``, ``mass`` {label: kg},
        ``deformables`` {label: {...}}, ``warnings``, ``collision`` (see :func:`collision_report`),
        and ``deformation`` (the per-frame vertices of deformables, {body name: (T, V, 3)}, not JSON)
    """
    from ovow._mujoco import import_mujoco
    from ovow.export.collision import collision_report, resolve_cache_dir, scene_hulls
    from ovow.export.flex import rest_shape, tetrahedralize
    from ovow.export.materials import base_rgba

    mujoco = import_mujoco()
    config = config or MjcfConfig()
    if not -scene.n_frames <= frame < scene.n_frames:
        raise ExportError(f"frame {frame} is out of range for a {scene.n_frames}-frame scene; pick 0..{scene.n_frames - 1}")
    frame = frame % scene.n_frames
    cache = resolve_cache_dir(cache_dir)
    if hulls is None:
        hulls = scene_hulls(scene, collision, cache_dir=cache)
    missing = [label for label in scene.labels if label not in hulls]
    if missing:
        raise ExportError(f"no collision hulls for {missing}; compute them with ovow.export.collision.scene_hulls(scene)")
    names = body_names(scene)
    has_flex = any(inst.motion == Motion.DEFORMABLE for inst in scene.instances)

    spec = mujoco.MjSpec()
    spec.modelname = "ovow_scene"
    spec.meshdir = ASSET_DIR
    spec.texturedir = ASSET_DIR
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    spec.option.timestep = config.timestep
    integrator = "discrete" if has_flex else config.integrator
    spec.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    spec.visual.global_.offwidth = max(640, scene.camera.width)
    spec.visual.global_.offheight = max(480, scene.camera.height)
    spec.visual.headlight.ambient = [float(x) for x in np.clip(scene.lighting.ambient, 0, 1)]
    assets: dict[str, bytes] = {}

    # ground plane and key light
    size = config.ground_size or max(2.0, 2.0 * _extent(scene))
    normal = scene.ground.normal
    spec.worldbody.add_geom(
        name=GROUND,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[size, size, 0.05],
        pos=(-scene.ground.offset * normal).tolist(),
        quat=_z_to(normal).tolist(),
        rgba=[0.55, 0.55, 0.55, 1.0],
    )
    sun = np.asarray(scene.lighting.sun_direction, dtype=np.float64)
    spec.worldbody.add_light(
        name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, dir=(-sun).tolist(), pos=(3.0 * sun).tolist()
    )

    # the video camera rides a mocap body that each keyframe moves
    cam_pos, cam_quat = _camera_poses(scene)
    cam_body = spec.worldbody.add_body(name=CAMERA_BODY, mocap=True, pos=cam_pos[frame].tolist(), quat=cam_quat[frame].tolist())
    width, height = scene.camera.width, scene.camera.height
    intrinsic = camera_intrinsic(scene.camera.K[frame], width, height)
    cam_body.add_camera(
        name="video",
        sensor_size=[width, height],
        resolution=[width, height],
        focal_pixel=intrinsic[:2],
        principal_pixel=intrinsic[2:],
    )

    report: dict = {"names": dict(sorted(names.items())), "frame": frame, "mass": {}, "deformables": {}, "warnings": []}
    deformation: dict[str, np.ndarray] = {}
    flex_nodes: dict[str, tuple] = {}  # body name -> (tet points (N, 3), rest surface (V, 3)), object frame
    for inst in scene.instances:
        name = names[inst.label]
        rgba = base_rgba(inst.mesh)
        material = spec.add_material(name=f"{name}_material", rgba=rgba.tolist())
        if inst.motion == Motion.DEFORMABLE:
            rest = rest_shape(inst, frame)  # unstrained at the start frame
            points, tets = tetrahedralize(rest, edge_length_fac=config.flex.edge_length_fac, cache_dir=cache)
            _add_deformable(spec, inst, name, frame, points, tets, material, config)
            deformation[name] = inst.vertices
            flex_nodes[name] = (points, rest.vertices)
            report["mass"][inst.label] = inst.effective_mass()
            report["deformables"][inst.label] = {
                "flex": name,
                "dof": config.flex.dof,
                "cellcount": list(config.flex.cellcount),
                "n_points": len(points),
                "n_tets": len(tets),
                "young": config.flex.young,
                "poisson": config.flex.poisson,
                "damping": config.flex.damping,
            }
        else:
            welded = fix_static and inst.motion == Motion.STATIC
            props = _add_rigid(spec, inst, name, frame, hulls[inst.label], material, rgba, assets, config, welded=welded)
            report["mass"][inst.label] = props.mass
    if deformation:
        from ovow.export.flex import TET_HELPER_SUFFIX

        for helper in [m for m in spec.meshes if m.name.endswith(TET_HELPER_SUFFIX)]:
            spec.delete(helper)  # make_flex copied the tetrahedra; the helper assets would only bloat the XML
        spec.add_text(name="ovow_deformation", data=DEFORMATION_FILE)
    spec.assets = assets
    _add_keyframes(spec, scene, names, flex_nodes, cam_pos, cam_quat, config)
    report["keyframes"] = scene.n_frames
    report["integrator"] = integrator
    report["collision"] = collision_report({label: hulls[label] for label in scene.labels})
    report["deformation"] = deformation
    return spec, report


def camera_intrinsic(K: np.ndarray, width: int, height: int) -> list[float]:
    """MuJoCo's ``intrinsic`` (fx, fy, principal offsets) of the pinhole ``K`` (3, 3), pixels.

    MuJoCo's intrinsic camera takes sensor size and focal/principal in one length unit;
    with the sensor size in pixels they are K's entries. MuJoCo's principal offset is the
    image centre's offset from the principal point (both axes; checked by rendering in
    tests/test_mjcf.py); OpenCV's principal point counts from the first pixel's centre.
    """
    return [float(K[0, 0]), float(K[1, 1]), float(width / 2.0 - (K[0, 2] + 0.5)), float(height / 2.0 - (K[1, 2] + 0.5))]


def _add_keyframes(spec, scene: Scene, names, flex_nodes, cam_pos, cam_quat, config: MjcfConfig) -> None:
    """One key per video frame; addresses come from a first compile of the spec."""
    from ovow._mujoco import import_mujoco
    from ovow.export.flex import node_displacements

    mujoco = import_mujoco()
    model = spec.compile()
    T = scene.n_frames
    qpos = np.tile(model.qpos0, (T, 1))
    qvel = np.zeros((T, model.nv))
    mocap_bodies = np.argsort(model.body_mocapid)[-model.nmocap :] if model.nmocap else np.zeros(0, int)
    mpos = np.tile(model.body_pos[mocap_bodies], (T, 1, 1))
    mquat = np.tile(model.body_quat[mocap_bodies], (T, 1, 1))
    camera = model.body_mocapid[model.body(CAMERA_BODY).id]
    mpos[:, camera], mquat[:, camera] = cam_pos, cam_quat
    nx, ny, nz = config.flex.nodes_per_axis()
    for inst in scene.instances:
        name = names[inst.label]
        bid = model.body(name).id
        if inst.motion == Motion.DEFORMABLE:
            # the mocap parent carries the pose, the flex nodes the deformation
            mid = model.body_mocapid[bid]
            mpos[:, mid] = inst.poses[:, :3, 3]
            mquat[:, mid] = _quat_wxyz(inst.poses[:, :3, :3])
            points, rest = flex_nodes[name]
            disp = node_displacements(inst, points, rest, config.flex)
            vel = np.gradient(disp, 1.0 / scene.fps, axis=0) if T > 1 else np.zeros_like(disp)
            fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, name)
            adr0 = model.flex_nodeadr[fid]
            for idx in range(nx * ny * nz):  # MuJoCo's node order (z fastest), as node_grid lays them out
                body = model.flex_nodebodyid[adr0 + idx]
                if model.body_jntnum[body] == 0:
                    continue  # a node MuJoCo pinned to the parent body: it follows the pose, no dofs of its own
                jnt = model.body_jntadr[body]
                adr, vadr = model.jnt_qposadr[jnt], model.jnt_dofadr[jnt]
                qpos[:, adr : adr + 3] = disp[:, idx]
                qvel[:, vadr : vadr + 3] = vel[:, idx]
            continue
        if model.body_jntnum[bid] == 0:  # welded static body
            continue
        jnt = model.body_jntadr[bid]
        adr, vadr = model.jnt_qposadr[jnt], model.jnt_dofadr[jnt]
        qpos[:, adr : adr + 3] = inst.poses[:, :3, 3]
        qpos[:, adr + 3 : adr + 7] = _quat_wxyz(inst.poses[:, :3, :3])
        qvel[:, vadr : vadr + 3], qvel[:, vadr + 3 : vadr + 6] = _velocities(inst.poses, scene.fps)
    for t in range(scene.n_frames):
        spec.add_key(
            name=f"frame_{t:04d}",
            time=t / scene.fps,
            qpos=qpos[t].tolist(),
            qvel=qvel[t].tolist(),
            mpos=mpos[t].ravel().tolist(),
            mquat=mquat[t].ravel().tolist(),
        )


# --------------------------------------------------------------------------- files


def _full_precision_xml(spec, xml: str) -> str:
    """``xml`` with body poses, inertials and keyframes rewritten from ``spec`` at float64 precision."""
    root = ET.fromstring(xml)
    for elem in root.iter("body"):
        name = elem.get("name")
        body = spec.body(name) if name else None
        if body is None:
            continue
        if "pos" in elem.attrib or np.any(body.pos):
            elem.set("pos", _vec(body.pos))
        if "quat" in elem.attrib or np.any(body.quat[1:]):
            elem.set("quat", _vec(body.quat))
        inertial = elem.find("inertial")
        if inertial is not None and body.explicitinertial and not np.isnan(body.fullinertia[0]):
            for attr in ("quat", "diaginertia"):
                inertial.attrib.pop(attr, None)
            inertial.set("pos", _vec(body.ipos))
            inertial.set("mass", _num(body.mass))
            inertial.set("fullinertia", _vec(body.fullinertia))
    for elem in root.iter("key"):
        key = spec.key(elem.get("name"))
        elem.set("time", _num(key.time))
        for attr in ("qpos", "qvel", "mpos", "mquat"):
            values = getattr(key, attr)
            if len(values):
                elem.set(attr, _vec(values))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def write_mjcf(
    scene: Scene,
    folder: Path,
    hulls: dict,
    *,
    frame: int = 0,
    fix_static: bool = False,
    cache_dir=None,
    config: MjcfConfig | None = None,
) -> dict:
    """Write ``scene.xml``, ``assets/`` (and ``deformation.npz``) into the existing ``folder`` (not atomic:
    see :func:`to_mjcf`). Arguments as for :func:`build_spec`; returns its JSON-able report plus ``files``."""
    spec, report = build_spec(scene, frame=frame, fix_static=fix_static, cache_dir=cache_dir, hulls=hulls, config=config)
    folder = Path(folder)
    (folder / ASSET_DIR).mkdir(parents=True, exist_ok=True)
    files = ["scene.xml"]
    for name, data in sorted(spec.assets.items()):
        (folder / ASSET_DIR / name).write_bytes(data)
        files.append(f"{ASSET_DIR}/{name}")
    (folder / "scene.xml").write_text(_full_precision_xml(spec, spec.to_xml()), encoding="utf-8")
    deformation = report.pop("deformation")
    if deformation:
        arrays = {}
        for inst in scene.instances:
            name = report["names"][inst.label]
            if name in deformation:
                arrays[f"{name}/vertices"] = deformation[name]
                arrays[f"{name}/faces"] = inst.mesh.faces
        # np.savez stamps zip members with the current time; a fixed-date writer keeps the bytes stable
        _savez_deterministic(folder / DEFORMATION_FILE, arrays)
        files.append(DEFORMATION_FILE)
    report["files"] = sorted(files)
    return report


def _savez_deterministic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` layout (readable by ``np.load``) with fixed zip timestamps and sorted members."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, buf.getvalue())


def to_mjcf(
    scene: Scene,
    out,
    *,
    frame: int = 0,
    fix_static: bool = False,
    collision="default",
    cache_dir=None,
    hulls: dict | None = None,
    config: MjcfConfig | None = None,
) -> Path:
    """Export ``scene`` as MJCF into the new folder ``out`` (atomically) and return ``out/scene.xml``.

    Arguments as for :func:`build_spec`. ``out/export_report.json`` records names, masses,
    hull methods, counts and times, fallbacks and warnings.
    """
    from ovow.export import export_one

    def write(tmp, hulls, cache):
        return write_mjcf(scene, tmp, hulls, frame=frame, fix_static=fix_static, cache_dir=cache, config=config)

    return export_one(scene, out, "mjcf", write, collision=collision, cache_dir=cache_dir, hulls=hulls) / "scene.xml"


def load_mujoco(
    scene: Scene,
    *,
    frame: int = 0,
    fix_static: bool = False,
    collision="default",
    cache_dir=None,
    hulls: dict | None = None,
    config: MjcfConfig | None = None,
):
    """``(MjModel, MjData)`` of ``scene`` without writing files, data reset to keyframe ``frame``.

    Arguments as for :func:`build_spec`.
    """
    from ovow._mujoco import import_mujoco

    mujoco = import_mujoco()
    spec, report = build_spec(
        scene, frame=frame, fix_static=fix_static, collision=collision, cache_dir=cache_dir, hulls=hulls, config=config
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, report["frame"])
    mujoco.mj_forward(model, data)
    return model, data
