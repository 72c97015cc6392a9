"""USD export: reload with pxr and compare by meaning (poses per frame, meshes, mass, camera, physics)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from ovow.errors import ExportError
from ovow.export.collision import HullSet, scene_hulls
from ovow.export.inertia import mass_properties
from ovow.export.usd import to_usd
from ovow.scene import Camera, Instance, Lighting, Mesh, Scene, make_pose
from ovow.synth.toy import look_at, toy_scene

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdPhysics, UsdShade, UsdValidation  # noqa: E402


def _validate(stage) -> list[str]:
    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    return [f"{e.GetType()}: {e.GetMessage()}" for e in context.Validate(stage)]


def _prims_by_label(stage) -> dict:
    out = {}
    for prim in stage.GetPrimAtPath("/World").GetChildren():
        attr = prim.GetAttribute("ovow:label")
        if attr:
            out[attr.Get()] = prim
    return out


def _squash_scene(n_frames: int = 6, seed: int = 0) -> Scene:
    """A deformable icosphere squashing while it slides, beside a static box; moving camera."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    colours = np.concatenate(
        [rng.integers(0, 256, (len(sphere.vertices), 3)), np.full((len(sphere.vertices), 1), 200)], 1
    )
    mesh = Mesh(sphere.vertices, sphere.faces, vertex_colors=colours)
    scale = np.stack([np.array([1 + 0.1 * s, 1 + 0.1 * s, 1 - 0.2 * s]) for s in np.linspace(0, 1, n_frames)])
    vertices = mesh.vertices[None] * scale[:, None, :]
    poses = np.stack([make_pose(t=[0.1 * s, 0.0, 0.05]) for s in np.linspace(0, 1, n_frames)])
    soft = Instance("ball_0", "deformable", mesh, poses, vertices=vertices, mass=0.2)
    box = trimesh.creation.box([0.1, 0.08, 0.06])
    hard = Instance(
        "box_1", "static", Mesh(box.vertices, box.faces), np.repeat(make_pose(t=[0.3, 0, 0.03])[None], n_frames, 0)
    )
    K = np.array([[100.0, 0, 70.0], [0, 110.0, 60.0], [0, 0, 1]])
    Ks = np.stack([K * [[1 + 0.01 * t], [1 + 0.01 * t], [1]] for t in range(n_frames)])
    E = np.stack([look_at([0.1 * t, -0.6, 0.5], [0.1, 0, 0]) for t in range(n_frames)])
    env = rng.uniform(0.0, 4.0, (16, 32, 3)).astype(np.float32)
    return Scene((soft, hard), Camera(Ks, E, 128, 120), lighting=Lighting(environment=env), fps=24.0)


def _export(scene, tmp_path, name="out", **kwargs):
    path = to_usd(scene, tmp_path / name, hulls=scene_hulls(scene, "hull"), **kwargs)
    return path, Usd.Stage.Open(str(path))


def test_rigid_scene_round_trip(tmp_path):
    scene = toy_scene(n_frames=7, motion="rigid", n_objects=3, seed=1)
    # a rotated, off-centre box: centre of mass away from the origin, full inertia tensor
    R = Gf.Matrix3d(Gf.Rotation(Gf.Vec3d(1, 2, 3), 50.0)).GetTranspose()
    box = trimesh.creation.box([0.12, 0.06, 0.03], transform=make_pose(np.array(R), [0.03, -0.02, 0.01]))
    colours = np.tile([10, 200, 90, 255], (len(box.vertices), 1))
    wedge = Instance(
        "wedge_3", "static", Mesh(box.vertices, box.faces, vertex_colors=colours), scene.instances[1].poses
    )
    scene = scene.with_instances([*scene.instances, wedge])
    path, stage = _export(scene, tmp_path)
    assert path.name == "scene.usd" and path.parent.name == "out"
    assert _validate(stage) == []
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetTimeCodesPerSecond() == scene.fps
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, scene.n_frames - 1)

    prims = _prims_by_label(stage)
    assert sorted(prims) == sorted(scene.labels)
    for inst in scene.instances:
        prim = prims[inst.label]
        assert prim.GetAttribute("ovow:motion").Get() == str(inst.motion)
        op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
        assert len(op.GetTimeSamples()) == (scene.n_frames if inst.motion == "rigid" else 0)
        for t in range(scene.n_frames):
            world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t)).T
            np.testing.assert_allclose(world, inst.poses[t], atol=1e-5)
        mesh = UsdGeom.Mesh(prim.GetChild("Mesh"))
        np.testing.assert_allclose(np.array(mesh.GetPointsAttr().Get()), inst.mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), inst.mesh.faces)
        colour = np.array(mesh.GetDisplayColorPrimvar().Get())
        linear = (inst.mesh.vertex_colors[:, :3] / 255.0) ** 2.2  # close to the sRGB curve
        np.testing.assert_allclose(colour, linear, atol=0.02)
        material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
        assert material and material.GetSurfaceOutput().HasConnectedSource()

        assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.MassAPI)
        assert UsdPhysics.RigidBodyAPI(prim).GetKinematicEnabledAttr().Get() is False
        props = mass_properties(inst)
        mass_api = UsdPhysics.MassAPI(prim)
        assert mass_api.GetMassAttr().Get() == pytest.approx(props.mass, rel=1e-6)
        np.testing.assert_allclose(mass_api.GetCenterOfMassAttr().Get(), props.com, atol=1e-7)
        q = mass_api.GetPrincipalAxesAttr().Get()
        R = np.array(Gf.Matrix3d(Gf.Rotation(Gf.Quatd(q)))).T  # Gf is row-major: transpose to column axes
        tensor = R @ np.diag(mass_api.GetDiagonalInertiaAttr().Get()) @ R.T
        np.testing.assert_allclose(tensor, props.inertia, rtol=1e-5, atol=1e-6 * np.abs(props.inertia).max())

    # the UsdPhysics parser sees every instance as a body with its hulls as colliders
    parsed = UsdPhysics.UsdPhysicsLoadStageFromPrimRange(stage, ["/World"])
    bodies = dict(zip(*parsed[UsdPhysics.ObjectType.RigidBody]))
    assert len(bodies) == len(scene.instances)
    for inst in scene.instances:
        desc = bodies[prims[inst.label].GetPath()]
        assert len(desc.collisions) == 1
        hull = stage.GetPrimAtPath(desc.collisions[0])
        assert UsdGeom.Imageable(hull).GetPurposeAttr().Get() == UsdGeom.Tokens.guide
        assert UsdPhysics.MeshCollisionAPI(hull).GetApproximationAttr().Get() == UsdPhysics.Tokens.convexHull
    (gravity_scene,) = parsed[UsdPhysics.ObjectType.Scene][1]
    np.testing.assert_allclose(gravity_scene.gravityDirection, [0, 0, -1])
    assert stage.GetPrimAtPath("/World/Ground").HasAPI(UsdPhysics.CollisionAPI)
    assert not stage.GetPrimAtPath("/World/EnvironmentLight")  # no environment map in toy scenes


def test_deformable_points_camera_and_dome_light(tmp_path):
    scene = _squash_scene()
    path, stage = _export(scene, tmp_path, filename="scene.usda")
    assert _validate(stage) == []
    prims = _prims_by_label(stage)
    soft = scene.instance("ball_0")
    mesh = UsdGeom.Mesh(prims["ball_0"].GetChild("Mesh"))
    assert prims["ball_0"].GetAttribute("ovow:motion").Get() == "deformable"
    assert mesh.GetPointsAttr().GetNumTimeSamples() == scene.n_frames
    xform_cache = UsdGeom.XformCache()
    for t in range(scene.n_frames):
        points = np.array(mesh.GetPointsAttr().Get(t), dtype=np.float64)
        np.testing.assert_allclose(points, soft.vertices[t], atol=1e-6)
        xform_cache.SetTime(t)
        to_world = np.array(xform_cache.GetLocalToWorldTransform(mesh.GetPrim())).T
        world = points @ to_world[:3, :3].T + to_world[:3, 3]
        np.testing.assert_allclose(world, scene.world_vertices("ball_0", t), atol=1e-5)
        extent = np.array(mesh.GetExtentAttr().Get(t))
        np.testing.assert_allclose(extent, [soft.vertices[t].min(0), soft.vertices[t].max(0)], atol=1e-6)
    opacity = np.array(mesh.GetDisplayOpacityPrimvar().Get())
    np.testing.assert_allclose(opacity, 200 / 255, atol=1e-6)
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    surface = UsdShade.Shader(material.GetPrim().GetChild("PreviewSurface"))
    (source,) = surface.GetInput("opacity").GetConnectedSources()[0]
    assert UsdShade.Shader(source.source.GetPrim()).GetInput("varname").Get() == "displayOpacity"
    report = json.loads((path.parent / "export_report.json").read_text())
    assert any("deformable" in w for w in report["usd"]["warnings"])

    # camera: project points with the USD frustum and with OpenCV K / extrinsics; same pixels
    usd_cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert usd_cam.GetFocalLengthAttr().GetNumTimeSamples() == scene.n_frames  # K varies per frame
    points = scene.world_vertices("box_1", 0)
    for t in (0, scene.n_frames - 1):
        frustum = usd_cam.GetCamera(t).frustum
        M = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
        ndc = np.array([M.Transform(Gf.Vec3d(*p)) for p in points])
        W, H = scene.camera.width, scene.camera.height
        uv_usd = np.stack([(ndc[:, 0] + 1) / 2 * W - 0.5, (1 - ndc[:, 1]) / 2 * H - 0.5], axis=1)
        uv_cv, depth = scene.camera.project(points, t)
        assert (depth > 0).all()
        np.testing.assert_allclose(uv_usd, uv_cv, atol=1e-3)

    dome = UsdLux.DomeLight(stage.GetPrimAtPath("/World/EnvironmentLight"))
    asset = dome.GetTextureFileAttr().Get()
    assert asset.path == "./environment.hdr"
    import cv2

    hdr = cv2.imread(asset.resolvedPath, cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    np.testing.assert_allclose(hdr, scene.lighting.environment, rtol=0.02, atol=0.02)


def test_fix_static_textures_and_determinism(tmp_path):
    rng = np.random.default_rng(3)
    box = trimesh.creation.box([0.1, 0.1, 0.1])
    textured = Mesh(box.vertices, box.faces, uv=rng.random((8, 2)), texture=rng.integers(0, 256, (8, 8, 3)))
    scene = toy_scene(n_frames=4, motion="rigid", n_objects=2, seed=2)
    scene = scene.with_instances(
        [*scene.instances, Instance("crate_2", "static", textured, np.repeat(make_pose(t=[0, 0.4, 0.05])[None], 4, 0))]
    )
    hulls = scene_hulls(scene, "hull")
    for suffix in ("usd", "usda"):
        a = to_usd(scene, tmp_path / f"a_{suffix}", hulls=hulls, fix_static=True, filename=f"scene.{suffix}")
        b = to_usd(scene, tmp_path / f"b_{suffix}", hulls=hulls, fix_static=True, filename=f"scene.{suffix}")
        assert a.read_bytes() == b.read_bytes()
    stage = Usd.Stage.Open(str(tmp_path / "a_usda" / "scene.usda"))
    assert _validate(stage) == []
    for label, prim in _prims_by_label(stage).items():
        kinematic = UsdPhysics.RigidBodyAPI(prim).GetKinematicEnabledAttr().Get()
        assert kinematic == (scene.instance(label).motion == "static")
    crate = _prims_by_label(stage)["crate_2"].GetChild("Mesh")
    st = UsdGeom.PrimvarsAPI(crate).GetPrimvar("st")
    np.testing.assert_allclose(np.array(st.Get()), textured.uv, atol=1e-6)
    material, _ = UsdShade.MaterialBindingAPI(crate).ComputeBoundMaterial()
    shader = UsdShade.Shader(stage.GetPrimAtPath(material.GetPath().AppendChild("Texture")))
    import cv2

    image = cv2.imread(shader.GetInput("file").Get().resolvedPath)[:, :, ::-1]
    np.testing.assert_array_equal(image, textured.texture)


def test_hostile_labels_stay_inside_out(tmp_path):
    labels = ['<a "b">', "杯子_0", "x" * 200, "mug 0", "mug?0", "Camera", "Looks"]
    base = toy_scene(n_frames=3, motion="rigid", n_objects=len(labels), seed=4)
    scene = base.with_instances(
        [Instance(label, inst.motion, inst.mesh, inst.poses) for label, inst in zip(labels, base.instances)]
    )
    path, stage = _export(scene, tmp_path)
    assert _validate(stage) == []
    prims = _prims_by_label(stage)
    assert sorted(prims) == sorted(labels)
    assert len({p.GetName() for p in prims.values()} | {"Camera", "Looks"}) == len(labels) + 2
    assert UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    out = (tmp_path / "out").resolve()
    for f in out.rglob("*"):
        assert f.resolve().is_relative_to(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_errors_leave_nothing(tmp_path):
    scene = toy_scene(n_frames=2, motion="static", n_objects=2)
    hulls = scene_hulls(scene, "hull")
    with pytest.raises(ExportError, match="no collision hulls"):
        to_usd(scene, tmp_path / "a", hulls={scene.labels[0]: hulls[scene.labels[0]]})
    with pytest.raises(ExportError, match=r"\.usda"):
        to_usd(scene, tmp_path / "b", hulls=hulls, filename="scene.obj")
    assert list(tmp_path.iterdir()) == []


def test_multiple_hulls_each_a_collider(tmp_path):
    scene = toy_scene(n_frames=2, motion="static", n_objects=1)
    (label,) = scene.labels
    halves = []
    for side in (-1, 1):
        half = trimesh.creation.box([0.02, 0.02, 0.02], transform=make_pose(t=[0.01 * side, 0, 0]))
        halves.append((half.vertices, half.faces))
    path = to_usd(scene, tmp_path / "out", hulls={label: HullSet(tuple(halves), "coacd", 0.0)})
    stage = Usd.Stage.Open(str(path))
    parsed = UsdPhysics.UsdPhysicsLoadStageFromPrimRange(stage, ["/World"])
    (body,) = parsed[UsdPhysics.ObjectType.RigidBody][1]
    assert len(body.collisions) == 2
    for k, hull_path in enumerate(sorted(body.collisions)):
        points = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(hull_path)).GetPointsAttr().Get())
        np.testing.assert_allclose(points, halves[k][0], atol=1e-7)


def test_principal_axes_rebuild_the_tensor():
    from ovow.export.usd import principal_axes

    rng = np.random.default_rng(11)
    tensors = [np.diag([3.0, 1.0, 2.0])] + [(lambda a: a @ a.T)(rng.normal(size=(3, 3))) for _ in range(20)]
    for inertia in tensors:
        moments, R = principal_axes(inertia)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ np.diag(moments) @ R.T, inertia, atol=1e-12)
    # an already diagonal tensor keeps the object axes
    np.testing.assert_array_equal(principal_axes(tensors[0])[1], np.eye(3))
