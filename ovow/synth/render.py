"""Render a :class:`~ovow.Scene` with MuJoCo's offscreen renderer into an RGB-D sequence folder.

Output (the RGB-D layout of DESIGN.md, plus the ground truth)::

    DIR/rgb/000000.png      8-bit RGB
    DIR/depth/000000.png    16-bit millimetres along the optical axis, 0 = nothing hit
    DIR/masks/000000.png    instance ids: instance index + 1, 0 = ground / background
    DIR/cam_K.txt           3x3 intrinsics, row-major
    DIR/meta.json           {"fps", "depth_scale": 0.001, "instances": {"1": "mug_0", ...}, ...}
    DIR/gt/                 the scene bundle rendered (``ovow.load``)

Static and rigid instances are mesh geoms on mocap bodies moved to ``poses[t]``;
deformable ones are surface flexes (dim 2) whose vertices are set to the frame's world
vertices, so what is drawn is exactly the ground-truth geometry. Each instance is drawn
in its colour (the mean of its vertex colours), rigid ones with a procedural cube-mapped
pattern in shades of it (``textures=True``); texture images in the scene are not drawn.

Speed: shadows and multisampling are off by default (``<quality shadowsize="0"
offsamples="0"/>``, 3-5x faster on software GL). The cost in realism: no cast shadows,
so objects lose the contact cue that grounds them visually, and silhouettes are
aliased (stair-stepped at 512 px). Depth and masks are unaffected: they are never
blended.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ovow._mujoco import import_mujoco, make_renderer
from ovow.errors import OvowError
from ovow.io.atomic import atomic_dir
from ovow.progress import progress
from ovow.scene import Motion, Scene
from ovow.synth.sim import compile_spec, quat_wxyz

#: metres per depth unit in depth/*.png
DEPTH_SCALE = 0.001
#: clipping planes, metres (the 24-bit depth buffer keeps < 0.1 mm resolution at 3 m with znear 1 cm)
ZNEAR, ZFAR = 0.01, 30.0
#: MuJoCo's object types in segmentation images
_MJOBJ_GEOM, _MJOBJ_FLEX = 5, 9
#: MuJoCo's camera looks down -Z with +Y up; OpenCV's looks down +Z with +Y down
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


def _fovy(scene: Scene) -> np.ndarray:
    """(T,) vertical field of view (degrees) per frame; raises when K is not a MuJoCo camera."""
    K = scene.camera.K
    W, H = scene.camera.width, scene.camera.height
    centred = np.allclose(K[:, 0, 2], (W - 1) / 2, atol=1e-6) and np.allclose(K[:, 1, 2], (H - 1) / 2, atol=1e-6)
    if not centred or not np.allclose(K[:, 0, 0], K[:, 1, 1], rtol=1e-9) or np.abs(K[:, 0, 1]).max() > 1e-12:
        raise OvowError(
            "MuJoCo renders square pixels with the principal point at the image centre; this scene's K is not "
            "of that form (fx == fy, cx = (W-1)/2, cy = (H-1)/2, no skew). Re-centre the intrinsics before rendering"
        )
    return np.degrees(2.0 * np.arctan(0.5 * H / K[:, 1, 1]))


def _colour(inst) -> list[float]:
    colors = inst.mesh.vertex_colors
    rgba = np.array([180, 180, 180, 255.0]) if colors is None else colors.astype(np.float64).mean(axis=0)
    return (rgba / 255.0).tolist()


def _pattern(spec, name: str, rgba: list[float]) -> str:
    """A material ``name``: a cube-mapped checker in two shades of ``rgba`` with light speckles.

    Cube textures need no texture coordinates (MuJoCo shrink-wraps them around the
    object), so every mesh gets surface detail that moves with it, which photometric
    trackers and matchers need, while its mean colour stays the instance's colour.
    """
    mujoco = import_mujoco(render=True)
    base = np.asarray(rgba[:3])
    spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_CUBE, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     width=64, height=64, rgb1=np.clip(base * 1.1, 0, 1).tolist(), rgb2=(base * 0.7).tolist(),
                     mark=mujoco.mjtMark.mjMARK_RANDOM, markrgb=np.clip(base * 0.5 + 0.5, 0, 1).tolist(), random=0.04)
    material = spec.add_material(name=name, specular=0.3, shininess=0.3)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return name


def build_model(scene: Scene, *, shadows: bool = False, multisample: bool = False, textures: bool = True):
    """The MuJoCo model that draws ``scene``: (model, geom id -> instance, flex id -> instance).

    With ``textures`` rigid and static meshes carry a procedural pattern in their colour
    (see :func:`_pattern`); soft surfaces are drawn plain.
    """
    mujoco = import_mujoco(render=True)
    W, H = scene.camera.width, scene.camera.height
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth = W
    spec.visual.global_.offheight = H
    spec.visual.quality.shadowsize = 4096 if shadows else 0
    spec.visual.quality.offsamples = 4 if multisample else 0
    spec.stat.extent = 1.0  # so znear / zfar below are in metres
    spec.visual.map.znear = ZNEAR
    spec.visual.map.zfar = ZFAR
    spec.visual.headlight.ambient = scene.lighting.ambient.tolist()
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     width=64, height=64, rgb1=[0.55, 0.65, 0.8], rgb2=[0.9, 0.9, 0.92])
    # the ground carries texture (a checker with speckle) so that RGB constrains its geometry
    spec.add_texture(name="ground", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     width=512, height=512, rgb1=[0.42, 0.36, 0.3], rgb2=[0.62, 0.58, 0.52],
                     mark=mujoco.mjtMark.mjMARK_RANDOM, markrgb=[0.25, 0.22, 0.2], random=0.03)
    ground = spec.add_material(name="ground", texrepeat=[8, 8], texuniform=True, specular=0.1)
    ground.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "ground"
    n = scene.ground.normal
    R_ground = np.eye(3) if np.allclose(n, [0, 0, 1]) else _frame_with_z(n)
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[6, 6, 0.1], material="ground",
                            pos=(-scene.ground.offset * n).tolist(), quat=quat_wxyz(R_ground).tolist(), contype=0, conaffinity=0)
    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=(3 * scene.lighting.sun_direction).tolist(),
                             dir=(-scene.lighting.sun_direction).tolist(), diffuse=[0.65, 0.65, 0.65], specular=[0.2, 0.2, 0.2],
                             castshadow=shadows)
    spec.worldbody.add_camera(name="cam", fovy=float(_fovy(scene)[0]))
    geom_owner, flex_owner = {}, {}
    for k, inst in enumerate(scene.instances):
        if inst.motion == Motion.DEFORMABLE:
            flex = spec.add_flex()
            flex.name = f"i{k}"
            flex.dim = 2
            flex.radius = 0.0
            flex.vertbody = ["world"] * len(inst.mesh.vertices)
            flex.vert = inst.world_vertices(0).ravel().tolist()
            flex.elem = inst.mesh.faces[:, ::-1].ravel().tolist()  # MuJoCo lights dim-2 flexes from the other side
            flex.rgba = _colour(inst)
            flex.contype = flex.conaffinity = 0
            flex_owner[f"i{k}"] = k
        else:
            spec.add_mesh(name=f"i{k}", uservert=inst.mesh.vertices.ravel().tolist(), userface=inst.mesh.faces.ravel().tolist())
            body = spec.worldbody.add_body(name=f"i{k}", mocap=True)
            geom = body.add_geom(name=f"i{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"i{k}", rgba=_colour(inst),
                                 contype=0, conaffinity=0)
            if textures:
                geom.material = _pattern(spec, f"i{k}", _colour(inst))
                geom.rgba = [1.0, 1.0, 1.0, 1.0]  # the material's texture carries the colour
            geom_owner[f"i{k}"] = k
    model = compile_spec(spec, "render model")
    geom_lut = np.zeros(model.ngeom + 1, np.int32)
    for name, k in geom_owner.items():
        geom_lut[model.geom(name).id] = k + 1
    flex_lut = np.zeros(model.nflex + 1, np.int32)
    for name, k in flex_owner.items():
        flex_lut[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, name)] = k + 1
    return model, geom_lut, flex_lut


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third column is the unit vector ``z``."""
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


class _FramePoser:
    """Moves the model's bodies, flex vertices and camera to frame t of the scene."""

    def __init__(self, scene: Scene, model):
        mujoco = import_mujoco(render=True)
        self.mujoco, self.scene, self.model = mujoco, scene, model
        self.data = mujoco.MjData(model)
        self.fovy = _fovy(scene)
        self.mocap = {k: model.body(f"i{k}").mocapid[0] for k, inst in enumerate(scene.instances) if inst.motion != Motion.DEFORMABLE}
        self.flex = {}
        for k, inst in enumerate(scene.instances):
            if inst.motion == Motion.DEFORMABLE:
                fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"i{k}")
                start = model.flex_vertadr[fid]
                self.flex[k] = slice(start, start + model.flex_vertnum[fid])

    def pose(self, t: int) -> None:
        m, d = self.model, self.data
        for k, mid in self.mocap.items():
            T = self.scene.instances[k].poses[t]
            d.mocap_pos[mid] = T[:3, 3]
            d.mocap_quat[mid] = quat_wxyz(T[:3, :3])
        for k, sl in self.flex.items():
            m.flex_vert[sl] = self.scene.instances[k].world_vertices(t)
        cam_to_world = self.scene.camera.camera_to_world(t)
        m.cam_pos[0] = cam_to_world[:3, 3]
        m.cam_quat[0] = quat_wxyz(cam_to_world[:3, :3] @ _CV_TO_GL)
        m.cam_fovy[0] = self.fovy[t]
        self.mujoco.mj_kinematics(m, d)
        self.mujoco.mj_flex(m, d)
        self.mujoco.mj_camlight(m, d)


class _Offscreen:
    """MuJoCo's offscreen pipeline with two passes per frame instead of the ``mujoco.Renderer``'s three.

    Pass 1 draws colour; pass 2 draws segment ids and reads the depth buffer with them
    (segment rendering is also how ``mujoco.Renderer`` gets its most accurate depth).
    The scene is updated once per frame for both passes.
    """

    def __init__(self, model, width: int, height: int):
        mujoco = import_mujoco(render=True)
        self.mujoco, self.model = mujoco, model
        try:
            self.gl = mujoco.GLContext(width, height)
            self.gl.make_current()
            self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except Exception:  # GL platform errors come as several types; make_renderer words them with the fix
            make_renderer(model, height, width).close()
            raise
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.context)
        self.context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = 0
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb = np.empty((height, width, 3), np.uint8)
        self.ids = np.empty((height, width, 3), np.uint8)
        self.zbuf = np.empty((height, width), np.float32)

    def frame(self, data) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """rgb (H, W, 3) uint8, depth (H, W) float32 metres, segment ids (H, W) (0 = none), objtype, objid per segment."""
        mujoco, scene = self.mujoco, self.scene
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL.value, scene)
        mujoco.mjr_render(self.rect, scene, self.context)
        mujoco.mjr_readPixels(self.rgb, None, self.rect, self.context)
        segment, idcolor = mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR
        scene.flags[segment] = scene.flags[idcolor] = True
        try:
            mujoco.mjr_render(self.rect, scene, self.context)
            mujoco.mjr_readPixels(self.ids, self.zbuf, self.rect, self.context)
        finally:
            scene.flags[segment] = scene.flags[idcolor] = False
        ids = self.ids.astype(np.int64)
        segid = ids[..., 0] + ids[..., 1] * 256 + ids[..., 2] * 65536
        n = scene.ngeom
        objtype = np.full(n + 1, -1, np.int64)
        objid = np.full(n + 1, -1, np.int64)
        for g in scene.geoms[:n]:
            if g.segid != -1:
                objtype[g.segid + 1], objid[g.segid + 1] = g.objtype, g.objid
        return np.flipud(self.rgb).copy(), np.flipud(self._metric(self.zbuf)), np.flipud(segid), objtype, objid

    def _metric(self, zbuf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer -> metres along the optical axis (the formula of ``mujoco.Renderer``)."""
        extent = self.model.stat.extent
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        return (d / (zbuf.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        self.context.free()
        self.gl.free()


def render_frames(scene: Scene, *, shadows: bool = False, multisample: bool = False, textures: bool = True):
    """Yield ``(t, rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = nothing), mask (H, W) int32)`` per frame."""
    model, geom_lut, flex_lut = build_model(scene, shadows=shadows, multisample=multisample, textures=textures)
    poser = _FramePoser(scene, model)
    camera = _Offscreen(model, scene.camera.width, scene.camera.height)
    try:
        for t in range(scene.n_frames):
            poser.pose(t)
            rgb, depth, segid, objtype, objid = camera.frame(poser.data)
            depth[depth >= 0.999 * ZFAR] = 0.0  # the sky: no reading
            # segment -> instance id through the geom / flex that drew it
            owner = np.zeros(len(objtype), np.int32)
            geoms = objtype == _MJOBJ_GEOM
            owner[geoms] = geom_lut[objid[geoms]]
            flexes = objtype == _MJOBJ_FLEX
            owner[flexes] = flex_lut[objid[flexes]]
            mask = owner[np.clip(segid, 0, len(owner) - 1)]
            yield t, rgb, depth, mask
    finally:
        camera.close()


def render(scene: Scene, out_dir, *, shadows: bool = False, multisample: bool = False, textures: bool = True,
           write_gt: bool = True) -> Path:
    """Render every frame of ``scene`` into an RGB-D sequence folder ``out_dir`` (atomic).

    Parameters
    ----------
    scene : the scene to film; its camera gives K (square pixels, centred principal point) and poses
    out_dir : folder to create (must not exist or be empty)
    shadows, multisample : realism switches, off for speed (see the module docstring)
    textures : draw a procedural pattern in each rigid object's colour (else plain colour)
    write_gt : also write the scene bundle to ``out_dir/gt``

    Returns
    -------
    the output folder
    """
    import cv2

    if len(scene.instances) > 65535:
        raise OvowError("masks are 16-bit PNGs: at most 65535 instances can be rendered")
    K = scene.camera.K
    if np.abs(K - K[:1]).max() > 1e-9:
        raise OvowError("an RGB-D folder has one cam_K.txt; render a scene whose intrinsics do not change over frames")
    mask_dtype = np.uint8 if len(scene.instances) < 256 else np.uint16
    # fast zlib level and one fixed filter: adaptive filtering doubled the encoding time for ~5 % smaller files
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    with atomic_dir(out_dir) as tmp:
        for sub in ("rgb", "depth", "masks"):
            (tmp / sub).mkdir()
        pending = []
        # PNG encoding releases the GIL: overlap it with rendering the next frame
        with ThreadPoolExecutor(max_workers=2) as pool:
            frames = render_frames(scene, shadows=shadows, multisample=multisample, textures=textures)
            for t, rgb, depth, mask in progress(frames, "synth: render", total=scene.n_frames):
                name = f"{t:06d}.png"
                mm = np.round(depth / DEPTH_SCALE)
                mm[mm > 65535] = 0  # beyond the 16-bit range: report no reading rather than a wrong one
                pending += [
                    pool.submit(cv2.imwrite, str(tmp / "rgb" / name), np.ascontiguousarray(rgb[:, :, ::-1]), png),
                    pool.submit(cv2.imwrite, str(tmp / "depth" / name), mm.astype(np.uint16), png),
                    pool.submit(cv2.imwrite, str(tmp / "masks" / name), mask.astype(mask_dtype), png),
                ]
            if not all(f.result() for f in pending):
                raise OvowError(f"could not write PNG files under {tmp}; check free disk space and permissions")
        np.savetxt(tmp / "cam_K.txt", K[0], fmt="%.10f")
        meta = {
            "fps": scene.fps,
            "depth_scale": DEPTH_SCALE,
            "instances": {str(k + 1): inst.label for k, inst in enumerate(scene.instances)},
            "motion": {inst.label: str(inst.motion) for inst in scene.instances},
            "width": scene.camera.width,
            "height": scene.camera.height,
            "n_frames": scene.n_frames,
            "generator": scene.meta.get("source", "ovow.synth.render"),
            "seed": scene.meta.get("seed"),
            "render": {"shadows": shadows, "multisample": multisample, "textures": textures, "renderer": "mujoco"},
            "ground_truth": "gt" if write_gt else None,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        if write_gt:
            scene.save(tmp / "gt")
    return Path(out_dir)
