"""USD export: ``OUT/scene.usd`` (``.usda`` / ``.usdc`` by file name), the 4D scene with physics.

Layout (the DESIGN.md contract):

- stage: ``upAxis = Z``, ``metersPerUnit = 1``, ``defaultPrim = /World``,
  ``timeCodesPerSecond = fps``, time code = video frame index, codes 0 .. n_frames - 1;
- ``/World/<name>``: an ``Xform`` per instance whose transform is the instance pose
  (object-to-world; one sample per frame for rigid and deformable, a constant for static),
  with ``string ovow:motion`` and ``string ovow:label`` (the original label), UsdPhysics
  ``RigidBodyAPI`` (kinematic for static instances with ``fix_static``) and ``MassAPI``
  (mass, centre of mass, principal inertia and axes from :mod:`ovow.export.inertia`);
- ``/World/<name>/Mesh``: the visual mesh in the Xform frame, ``points`` sampled per
  frame for deformables; colour as ``primvars:displayColor`` (linear RGB) and a bound
  ``UsdPreviewSurface`` reading it, or reading the texture (``textures/<name>.png``);
- ``/World/<name>/Collision/hull_NNN``: the convex hulls, guide purpose, with
  ``CollisionAPI`` and ``MeshCollisionAPI`` (``convexHull``);
- ``/World/Camera``: the video camera, camera-to-world per frame in the USD convention
  (looks down -Z, +Y up: OpenCV's Y and Z flipped), focal length and apertures from K,
  principal point as aperture offsets;
- ``/World/PhysicsScene`` (gravity -Z, 9.81 m/s^2), ``/World/Ground`` (a collision plane),
  ``/World/KeyLight`` (a distant light along ``lighting.sun_direction``) and, when the
  scene has an environment map, ``/World/EnvironmentLight``: a ``DomeLight`` reading
  ``environment.hdr`` written beside the USD file.

Instance names come from :func:`ovow.export.names.unique_safe_names`; a name that would
take one of the fixed prim names above gets ``_obj`` appended.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ovow.export.materials import base_rgba, srgb_to_linear, texture_png, vertex_rgba_linear
from ovow.scene import Instance, Motion, Scene

#: prim names under /World that the layout fixes; instances never take them
RESERVED_NAMES = ("Camera", "PhysicsScene", "Ground", "KeyLight", "EnvironmentLight", "Looks")
#: standard gravity, m/s^2
GRAVITY = 9.81
#: horizontal aperture (mm) the camera is written with: a 35 mm full-frame sensor width
SENSOR_WIDTH_MM = 36.0
#: near and far clipping distances of the exported camera, metres
CLIPPING_RANGE = (0.01, 1000.0)
#: USD flips OpenCV's camera Y (down -> up) and Z (forward -> backward)
_CV_TO_USD = np.diag([1.0, -1.0, -1.0, 1.0])


def usd_names(scene: Scene) -> dict[str, str]:
    """``{label: prim name}``: unique identifiers that avoid :data:`RESERVED_NAMES`."""
    from ovow.export.names import unique_names_avoiding

    return unique_names_avoiding(scene.labels, RESERVED_NAMES)


def _matrix(pose: np.ndarray):
    """Gf.Matrix4d of a column-vector (4, 4) transform (Gf matrices act on row vectors)."""
    from pxr import Gf

    return Gf.Matrix4d(np.asarray(pose, dtype=np.float64).T.tolist())


def _set_transform(xformable, poses: np.ndarray, animated: bool) -> None:
    """One ``xformOp:transform`` of ``poses`` (T, 4, 4): a sample per frame when ``animated``, else ``poses[0]``."""
    op = xformable.AddTransformOp()
    # the default value is frame 0, for readers that do not evaluate time (physics parsers at start)
    op.Set(_matrix(poses[0]))
    if animated:
        for t, pose in enumerate(poses):
            op.Set(_matrix(pose), float(t))


def _extent(points: np.ndarray):
    from pxr import Vt

    return Vt.Vec3fArray.FromNumpy(np.stack([points.min(axis=0), points.max(axis=0)]).astype(np.float32))


def _define_mesh(stage, path: str, vertices: np.ndarray, faces: np.ndarray):
    """A triangle ``UsdGeom.Mesh`` (no subdivision) with constant points (V, 3) and faces (F, 3)."""
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, dtype=np.int32).ravel()))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vertices, dtype=np.float32)))
    mesh.CreateExtentAttr(_extent(vertices))
    return mesh


def _appearance(stage, mesh, inst: Instance, name: str, folder: Path, files: list[str]) -> None:
    """displayColor (per vertex or constant) and a UsdPreviewSurface bound to the mesh."""
    from pxr import Sdf, UsdGeom, UsdShade, Vt

    src = inst.mesh
    api = UsdGeom.PrimvarsAPI(mesh)
    rgba = vertex_rgba_linear(src)
    translucent = rgba is not None and bool((src.vertex_colors[:, 3] < 255).any())
    if rgba is not None:
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(rgba[:, :3]))
        if translucent:
            mesh.CreateDisplayOpacityPrimvar(UsdGeom.Tokens.vertex).Set(Vt.FloatArray.FromNumpy(rgba[:, 3]))
    else:
        colour = srgb_to_linear(base_rgba(src)[:3]).astype(np.float32)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray.FromNumpy(colour[None]))

    material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
    surface = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    diffuse = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if translucent:
        alpha = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/OpacityReader")
        alpha.CreateIdAttr("UsdPrimvarReader_float")
        alpha.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayOpacity")
        alpha.CreateOutput("result", Sdf.ValueTypeNames.Float)
        surface.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(alpha.ConnectableAPI(), "result")
    if src.texture is not None:
        rel = f"textures/{name}.png"
        (folder / "textures").mkdir(exist_ok=True)
        (folder / rel).write_bytes(texture_png(src))
        files.append(rel)
        api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
            Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(src.uv, dtype=np.float32))
        )
        reader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        texture = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Texture")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{rel}"))
        texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        diffuse.ConnectToSource(texture.ConnectableAPI(), "rgb")
        texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    else:
        reader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/ColorReader")
        reader.CreateIdAttr("UsdPrimvarReader_float3")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float3)
        diffuse.ConnectToSource(reader.ConnectableAPI(), "result")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def principal_axes(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments (3,) and the rotation (3, 3) whose columns are the principal axes.

    ``inertia == R @ diag(moments) @ R.T`` with ``det(R) = +1``, as UsdPhysics
    ``diagonalInertia`` and ``principalAxes`` want them.
    """
    inertia = np.asarray(inertia, dtype=np.float64)
    off_diagonal = inertia - np.diag(np.diag(inertia))
    if np.abs(off_diagonal).max() <= 1e-12 * np.trace(inertia):
        # already principal in the object axes: keep them rather than eigh's arbitrary order
        return np.diag(inertia).copy(), np.eye(3)
    moments, R = np.linalg.eigh(inertia)
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    return moments, R


def _physics(prim, props, *, kinematic: bool) -> None:
    from pxr import Gf, UsdPhysics
    from scipy.spatial.transform import Rotation

    body = UsdPhysics.RigidBodyAPI.Apply(prim)
    body.CreateKinematicEnabledAttr(bool(kinematic))
    mass = UsdPhysics.MassAPI.Apply(prim)
    mass.CreateMassAttr(float(props.mass))
    mass.CreateCenterOfMassAttr(Gf.Vec3f(*map(float, props.com)))
    moments, R = principal_axes(props.inertia)
    mass.CreateDiagonalInertiaAttr(Gf.Vec3f(*map(float, moments)))
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    mass.CreatePrincipalAxesAttr(Gf.Quatf(float(w), float(x), float(y), float(z)))


def _colliders(stage, path: str, hull_set, friction: float) -> None:
    from pxr import UsdGeom, UsdPhysics, UsdShade

    UsdGeom.Scope.Define(stage, path)
    material = UsdShade.Material.Define(stage, f"{path}/PhysicsMaterial")
    physics_material = UsdPhysics.MaterialAPI.Apply(material.GetPrim())
    physics_material.CreateStaticFrictionAttr(float(friction))
    physics_material.CreateDynamicFrictionAttr(float(friction))
    for k, (hv, hf) in enumerate(hull_set.hulls):
        hull = _define_mesh(stage, f"{path}/hull_{k:03d}", np.asarray(hv), np.asarray(hf))
        hull.CreatePurposeAttr(UsdGeom.Tokens.guide)
        UsdPhysics.CollisionAPI.Apply(hull.GetPrim())
        UsdPhysics.MeshCollisionAPI.Apply(hull.GetPrim()).CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
        UsdShade.MaterialBindingAPI.Apply(hull.GetPrim()).Bind(
            material, UsdShade.Tokens.weakerThanDescendants, "physics"
        )


def camera_intrinsics(K: np.ndarray, width: int, height: int) -> dict[str, float]:
    """USD camera attributes (mm) reproducing the OpenCV intrinsics ``K`` (3, 3) of a ``width`` x ``height`` image.

    Pixel centres are at integer coordinates, so the image centre is ((W - 1) / 2, (H - 1) / 2);
    USD has one focal length, so non-square pixels go into the vertical aperture.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pitch_x = SENSOR_WIDTH_MM / width  # mm per pixel along x
    focal = fx * pitch_x
    pitch_y = focal / fy
    return {
        "focalLength": float(focal),
        "horizontalAperture": float(width * pitch_x),
        "verticalAperture": float(height * pitch_y),
        # USD's window centre sits at the offset; OpenCV's principal point is where the axis lands
        "horizontalApertureOffset": float(((width - 1) / 2.0 - cx) * pitch_x),
        "verticalApertureOffset": float((cy - (height - 1) / 2.0) * pitch_y),
    }


def _camera(stage, scene: Scene) -> None:
    from pxr import Gf, UsdGeom

    cam = scene.camera
    usd_cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam_to_world = np.linalg.inv(cam.world_to_camera) @ _CV_TO_USD
    _set_transform(usd_cam, cam_to_world, animated=True)
    usd_cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    usd_cam.CreateClippingRangeAttr(Gf.Vec2f(*CLIPPING_RANGE))
    varying = bool(np.abs(cam.K - cam.K[:1]).max() > 0)
    per_frame = [camera_intrinsics(K, cam.width, cam.height) for K in (cam.K if varying else cam.K[:1])]
    for key in per_frame[0]:
        attr = usd_cam.GetPrim().GetAttribute(key)
        if varying:
            for t, values in enumerate(per_frame):
                attr.Set(values[key], float(t))
        else:
            attr.Set(per_frame[0][key])


def _lights(stage, scene: Scene, folder: Path, files: list[str]) -> None:
    from pxr import Gf, Sdf, UsdGeom, UsdLux

    lighting = scene.lighting
    sun = UsdLux.DistantLight.Define(stage, "/World/KeyLight")
    # a distant light shines along its -Z: point its +Z at the light
    z = np.asarray(lighting.sun_direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    pose = np.eye(4)
    pose[:3, :3] = R
    sun.AddTransformOp().Set(_matrix(pose))
    if lighting.environment is None:
        return
    import cv2

    # Radiance HDR (RGBE); OpenCV wants BGR float32
    cv2.imwrite(str(folder / "environment.hdr"), np.ascontiguousarray(lighting.environment[:, :, ::-1]))
    files.append("environment.hdr")
    dome = UsdLux.DomeLight.Define(stage, "/World/EnvironmentLight")
    dome.CreateTextureFileAttr(Sdf.AssetPath("./environment.hdr"))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    # a latlong dome has +Y up in its own frame; the map has +Z (world up) at row 0
    UsdGeom.Xformable(dome).AddRotateXOp().Set(90.0)
    dome.CreateColorAttr(Gf.Vec3f(1.0, 1.0, 1.0))


def _ground(stage, scene: Scene) -> None:
    from pxr import UsdGeom, UsdPhysics, Vt

    n = np.asarray(scene.ground.normal, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(n, x), n], axis=1)
    pose[:3, 3] = -scene.ground.offset * n  # the plane point closest to the origin
    plane = UsdGeom.Plane.Define(stage, "/World/Ground")
    plane.CreateAxisAttr("Z")
    # a generous square: 4x the span of the objects' paths (cheaper than scene.diagonal over every frame)
    size = 10.0
    if scene.instances:
        centres = np.concatenate([inst.poses[:, :3, 3] for inst in scene.instances])
        radius = max(float(np.linalg.norm(inst.mesh.vertices, axis=1).max()) for inst in scene.instances)
        size = max(size, 4.0 * float(np.linalg.norm(np.ptp(centres, axis=0) + 2.0 * radius)))
    plane.CreateWidthAttr(size)
    plane.CreateLengthAttr(size)
    plane.CreateExtentAttr(Vt.Vec3fArray([(-size / 2, -size / 2, 0.0), (size / 2, size / 2, 0.0)]))
    plane.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([(0.5, 0.5, 0.5)]))
    plane.AddTransformOp().Set(_matrix(pose))
    UsdPhysics.CollisionAPI.Apply(plane.GetPrim())


def _instance(stage, inst: Instance, name: str, hull_set, folder: Path, files: list[str], *, fix_static: bool) -> None:
    from pxr import Sdf, UsdGeom, Vt

    from ovow.export.inertia import mass_properties

    root = f"/World/{name}"
    xform = UsdGeom.Xform.Define(stage, root)
    prim = xform.GetPrim()
    _set_transform(xform, inst.poses, animated=inst.motion != Motion.STATIC)
    prim.CreateAttribute("ovow:motion", Sdf.ValueTypeNames.String, custom=True).Set(str(inst.motion))
    prim.CreateAttribute("ovow:label", Sdf.ValueTypeNames.String, custom=True).Set(inst.label)
    if inst.description:
        prim.SetDocumentation(inst.description)
    mesh = _define_mesh(stage, f"{root}/Mesh", inst.mesh.vertices, inst.mesh.faces)
    if inst.motion == Motion.DEFORMABLE:
        points, extent = mesh.GetPointsAttr(), mesh.GetExtentAttr()
        verts32 = np.ascontiguousarray(inst.vertices, dtype=np.float32)
        # (T, 3, V) layout: numpy reduces a long contiguous last axis ~10x faster than a strided middle one
        by_axis = np.ascontiguousarray(verts32.transpose(0, 2, 1))
        lo, hi = by_axis.min(axis=2), by_axis.max(axis=2)
        for t in range(len(verts32)):
            points.Set(Vt.Vec3fArray.FromNumpy(verts32[t]), float(t))
            extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo[t], hi[t]])), float(t))
    _appearance(stage, mesh, inst, name, folder, files)
    _physics(prim, mass_properties(inst), kinematic=fix_static and inst.motion == Motion.STATIC)
    _colliders(stage, f"{root}/Collision", hull_set, inst.friction)


def write_usd(
    scene: Scene, folder: Path, hulls: dict, *, fix_static: bool = False, filename: str = "scene.usd"
) -> dict:
    """Write ``folder/filename`` (and its textures / environment map) for ``scene`` (not atomic: see :func:`to_usd`).

    Parameters
    ----------
    scene : the scene; poses (T, 4, 4) object-to-world, metres; camera in OpenCV convention
    folder : existing output folder
    hulls : ``{label: HullSet}`` from :func:`ovow.export.collision.scene_hulls`, object frame
    fix_static : make static instances kinematic rigid bodies
    filename : ``scene.usd`` / ``scene.usdc`` (binary crate) or ``scene.usda`` (text)

    Returns
    -------
    report : dict with ``files`` (relative paths written), ``names`` ({label: prim path}) and ``warnings``
    """
    from ovow.errors import ExportError, require
    from ovow.progress import progress

    require("pxr", "USD export", "usd-core")
    from pxr import Usd, UsdGeom, UsdPhysics

    if Path(filename).name != filename or Path(filename).suffix not in (".usd", ".usda", ".usdc"):
        raise ExportError(f"USD file name {filename!r} must be a plain name ending in .usd, .usda or .usdc")
    missing = [label for label in scene.labels if label not in hulls]
    if missing:
        raise ExportError(
            f"no collision hulls for {missing}; compute them with ovow.export.collision.scene_hulls(scene)"
        )
    folder = Path(folder)
    names = usd_names(scene)
    files = [filename]
    warnings = [
        f"{inst.label!r} is deformable: USD physics has no standard soft body, so it is a rigid body "
        "whose mesh points are time-sampled (use the MJCF export to simulate the deformation)"
        for inst in scene.instances
        if inst.motion == Motion.DEFORMABLE
    ]
    # CreateNew writes through the file format's own layer: .usd picks the binary crate format
    stage = Usd.Stage.CreateNew(str(folder / filename))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(scene.fps)
    stage.SetFramesPerSecond(scene.fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(scene.n_frames - 1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    physics_scene = UsdPhysics.Scene.Define(stage, "/World/PhysicsScene")
    physics_scene.CreateGravityDirectionAttr((0.0, 0.0, -1.0))
    physics_scene.CreateGravityMagnitudeAttr(GRAVITY)
    UsdGeom.Scope.Define(stage, "/World/Looks")
    for inst in progress(scene.instances, "USD instances"):
        _instance(stage, inst, names[inst.label], hulls[inst.label], folder, files, fix_static=fix_static)
    _camera(stage, scene)
    _ground(stage, scene)
    _lights(stage, scene, folder, files)
    stage.GetRootLayer().Save()
    return {
        "files": sorted(files),
        "names": {label: f"/World/{name}" for label, name in sorted(names.items())},
        "warnings": warnings,
    }


def to_usd(
    scene: Scene,
    out,
    *,
    fix_static: bool = False,
    collision: str = "default",
    cache_dir=None,
    hulls: dict | None = None,
    filename: str = "scene.usd",
) -> Path:
    """Export ``scene`` as USD into the new folder ``out`` (atomically) and return the USD file's path.

    Parameters
    ----------
    scene : the scene to export
    out : folder to create (must not exist, or be empty)
    fix_static : make static instances kinematic
    collision : collision decomposition preset of :data:`ovow.export.collision.PRESETS`
    cache_dir : folder caching the decomposition; None for the user's default cache, False for none
    hulls : precomputed ``{label: HullSet}``; skips the decomposition
    filename : ``scene.usd`` (binary), ``scene.usdc`` or ``scene.usda`` (text)

    ``out/export_report.json`` records the names used and every warning.
    """
    from ovow.export import export_one

    def write(tmp, hulls, cache):
        return write_usd(scene, tmp, hulls, fix_static=fix_static, filename=filename)

    return export_one(scene, out, "usd", write, collision=collision, cache_dir=cache_dir, hulls=hulls) / filename
