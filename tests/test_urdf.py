"""URDF export: reload in yourdfpy, check_urdf, pybullet and MuJoCo, and compare by meaning."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ovow.errors import ExportError
from ovow.export.collision import HullSet, scene_hulls
from ovow.export.inertia import mass_properties
from ovow.export.urdf import pose_to_xyz_rpy, to_urdf
from ovow.scene import Instance, Mesh, Scene, make_pose
from ovow.synth.toy import toy_scene

yourdfpy = pytest.importorskip("yourdfpy")


def _lopsided_scene(n_frames: int = 5) -> Scene:
    """toy_scene plus a rotated, off-centre box: its centre of mass is not the link origin
    and its inertia tensor has off-diagonal terms in the object axes."""
    scene = toy_scene(n_frames=n_frames, motion="rigid", n_objects=2, seed=5)
    R = Rotation.from_euler("xyz", [0.4, -0.3, 0.9]).as_matrix()
    box = trimesh.creation.box([0.12, 0.06, 0.03], transform=make_pose(R, [0.03, -0.02, 0.01]))
    colours = np.tile([200, 30, 90, 255], (len(box.vertices), 1))
    poses = np.stack(
        [make_pose(Rotation.from_euler("z", 0.2 * t).as_matrix(), [0.1 * t, 0.3, 0.05]) for t in range(n_frames)]
    )
    lopsided = Instance("wedge_2", "rigid", Mesh(box.vertices, box.faces, vertex_colors=colours), poses, density=700.0)
    return scene.with_instances([*scene.instances, lopsided])


def _two_hulls(inst: Instance) -> HullSet:
    """The mesh cut in two by the plane x = centroid x, each half capped: two convex hulls."""
    tm = inst.mesh.to_trimesh()
    origin = tm.vertices.mean(axis=0)
    halves = [tm.slice_plane(origin, normal, cap=True) for normal in ([1.0, 0, 0], [-1.0, 0, 0])]
    return HullSet(tuple((h.convex_hull.vertices, h.convex_hull.faces) for h in halves), "coacd", 0.0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    scene = _lopsided_scene()
    hulls = scene_hulls(scene, "hull")
    hulls["wedge_2"] = _two_hulls(scene.instance("wedge_2"))
    root = tmp_path_factory.mktemp("urdf")
    frames = (0, scene.n_frames - 1)
    paths = {t: to_urdf(scene, root / f"frame{t}", frame=t, hulls=hulls) for t in frames}
    return scene, hulls, paths


def _names(path) -> dict[str, str]:
    return json.loads((path.parent / "export_report.json").read_text())["urdf"]["names"]


def test_yourdfpy_round_trip(exported):
    scene, hulls, paths = exported
    for t, path in paths.items():
        names = _names(path)
        urdf = yourdfpy.URDF.load(
            str(path), build_collision_scene_graph=True, load_collision_meshes=True, force_collision_mesh=False
        )
        assert urdf.validate()
        assert sorted(urdf.link_map) == sorted([*names.values(), "world"])
        for inst in scene.instances:
            name = names[inst.label]
            np.testing.assert_allclose(urdf.get_transform(name, "world"), inst.poses[t], atol=1e-5)
            link = urdf.link_map[name]
            props = mass_properties(inst)
            assert link.inertial.mass == pytest.approx(props.mass, rel=1e-12)
            np.testing.assert_allclose(link.inertial.origin, make_pose(t=props.com), atol=1e-12)
            np.testing.assert_allclose(link.inertial.inertia, props.inertia, rtol=1e-12, atol=1e-18)
            assert len(link.collisions) == len(hulls[inst.label].hulls)
            visual = urdf.scene.geometry[f"{name}_visual"]
            assert len(visual.faces) == len(inst.mesh.faces)
            np.testing.assert_allclose(visual.volume, inst.mesh.volume, rtol=1e-6)
            np.testing.assert_allclose(visual.bounds, inst.mesh.bounds, atol=1e-7)
            np.testing.assert_array_equal(
                np.unique(visual.visual.vertex_colors[:, :3], axis=0),
                np.unique(inst.mesh.vertex_colors[:, :3], axis=0),
            )
            for k, (hv, _) in enumerate(hulls[inst.label].hulls):
                hull = urdf.collision_scene.geometry[f"{name}_hull_{k:03d}"]
                np.testing.assert_allclose(np.sort(hull.vertices, axis=0), np.sort(hv, axis=0), atol=1e-7)
            mean_rgb = inst.mesh.vertex_colors[:, :3].mean(axis=0) / 255.0
            np.testing.assert_allclose(link.visuals[0].material.color.rgba[:3], mean_rgb, atol=1e-5)


def test_check_urdf_accepts_every_file(exported):
    assert shutil.which("check_urdf"), "check_urdf (Debian liburdfdom-tools) is part of the test environment"
    _, _, paths = exported
    folder = paths[0].parent
    files = sorted(folder.glob("*.urdf"))
    assert len(files) == 1 + 3
    for f in files:
        result = subprocess.run(["check_urdf", str(f)], capture_output=True, text=True)
        assert result.returncode == 0, result.stdout + result.stderr


def test_pybullet_loads_each_object(exported):
    pybullet = pytest.importorskip("pybullet")
    scene, hulls, paths = exported
    names = _names(paths[0])
    client = pybullet.connect(pybullet.DIRECT)
    try:
        for inst in scene.instances:
            props = mass_properties(inst)
            for t in (0, scene.n_frames - 1):
                pose = inst.poses[t]
                quat = Rotation.from_matrix(pose[:3, :3]).as_quat()
                body = pybullet.loadURDF(
                    str(paths[0].parent / f"{names[inst.label]}.urdf"),
                    basePosition=pose[:3, 3].tolist(),
                    baseOrientation=quat.tolist(),
                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                    physicsClientId=client,
                )
                info = pybullet.getDynamicsInfo(body, -1, physicsClientId=client)
                mass, diagonal, local_pos, local_orn = info[0], np.array(info[2]), np.array(info[3]), info[4]
                assert mass == pytest.approx(props.mass, rel=1e-9)
                assert info[1] == pytest.approx(inst.friction)
                np.testing.assert_allclose(local_pos, props.com, atol=1e-9)
                R_inertia = Rotation.from_quat(local_orn).as_matrix()
                np.testing.assert_allclose(
                    R_inertia @ np.diag(diagonal) @ R_inertia.T, props.inertia, rtol=1e-6, atol=1e-12
                )
                # pybullet's base frame is the inertial frame: link frame @ (com, inertia axes)
                pos, orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=client)
                inertial = make_pose(R_inertia, props.com)
                np.testing.assert_allclose(pos, (pose @ inertial)[:3, 3], atol=1e-6)
                np.testing.assert_allclose(Rotation.from_quat(orn).as_matrix(), (pose @ inertial)[:3, :3], atol=1e-6)
                shapes = pybullet.getCollisionShapeData(body, -1, physicsClientId=client)
                assert len(shapes) == len(hulls[inst.label].hulls)
                assert len(pybullet.getVisualShapeData(body, physicsClientId=client)) == 1
    finally:
        pybullet.disconnect(client)


def test_mujoco_loads_scene_with_visuals(exported):
    from ovow._mujoco import import_mujoco

    mujoco = import_mujoco()
    scene, hulls, paths = exported
    for t, path in paths.items():
        names = _names(path)
        model = mujoco.MjModel.from_xml_path(str(path))
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        for inst in scene.instances:
            body = model.body(names[inst.label])
            np.testing.assert_allclose(data.xpos[body.id], inst.poses[t][:3, 3], atol=1e-5)
            xmat = data.xmat[body.id].reshape(3, 3)
            np.testing.assert_allclose(xmat, inst.poses[t][:3, :3], atol=1e-5)
            props = mass_properties(inst)
            assert model.body_mass[body.id] == pytest.approx(props.mass, rel=1e-6)
            np.testing.assert_allclose(model.body_ipos[body.id], props.com, atol=1e-6)
            R = Rotation.from_quat(model.body_iquat[body.id], scalar_first=True).as_matrix()
            tensor = R @ np.diag(model.body_inertia[body.id]) @ R.T
            np.testing.assert_allclose(tensor, props.inertia, rtol=1e-5, atol=1e-10)
            geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body.id]
            visual = [g for g in geoms if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0]
            assert len(visual) == 1 and len(geoms) == 1 + len(hulls[inst.label].hulls)
            assert model.jnt_type[model.body_jntadr[body.id]] == mujoco.mjtJoint.mjJNT_FREE


def test_fix_static_deformable_and_determinism(tmp_path):
    scene = toy_scene(n_frames=3, motion="static", n_objects=2, seed=6)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.04)
    squash = np.stack([sphere.vertices * [1, 1, 1 - 0.2 * t] for t in range(3)])
    poses = np.repeat(make_pose(t=[0, 0, 0.04])[None], 3, 0)
    soft = Instance("dough_2", "deformable", Mesh(sphere.vertices, sphere.faces), poses, vertices=squash)
    scene = scene.with_instances([*scene.instances, soft])
    hulls = scene_hulls(scene, "hull")
    a = to_urdf(scene, tmp_path / "a", fix_static=True, frame=-1, hulls=hulls)
    b = to_urdf(scene, tmp_path / "b", fix_static=True, frame=-1, hulls=hulls)
    files_a = sorted(
        p.relative_to(a.parent) for p in a.parent.rglob("*") if p.is_file() and p.name != "export_report.json"
    )
    files_b = sorted(
        p.relative_to(b.parent) for p in b.parent.rglob("*") if p.is_file() and p.name != "export_report.json"
    )
    assert files_a == files_b
    for rel in files_a:
        assert (a.parent / rel).read_bytes() == (b.parent / rel).read_bytes()
    report = json.loads((a.parent / "export_report.json").read_text())["urdf"]
    assert report["frame"] == 2
    assert any("dough_2" in w and "cannot express deformation" in w for w in report["warnings"])
    urdf = yourdfpy.URDF.load(str(a))
    kinds = {j.child: j.type for j in urdf.joint_map.values()}
    assert kinds == {"box_0": "fixed", "cylinder_1": "fixed", "dough_2": "floating"}
    # the deformable's link carries its template mesh
    np.testing.assert_allclose(urdf.scene.geometry["dough_2_visual"].bounds, soft.mesh.bounds, atol=1e-7)
    # MuJoCo keeps a (jointless) body per welded instance, placed at the chosen frame
    from ovow._mujoco import import_mujoco

    mujoco = import_mujoco()
    model = mujoco.MjModel.from_xml_path(str(a))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for inst in scene.instances:
        body = model.body(inst.label)
        assert body.jntnum[0] == (1 if inst.motion == "deformable" else 0)
        np.testing.assert_allclose(data.xpos[body.id], inst.poses[2][:3, 3], atol=1e-6)


def test_hostile_labels_and_textures(tmp_path):
    labels = ['<a "b">', "杯子_0", "y" * 200, "pot 1", "pot?1", "world", "scene", "pot_hull_000", "pot"]
    base = toy_scene(n_frames=2, motion="rigid", n_objects=len(labels), seed=7)
    instances = [Instance(label, inst.motion, inst.mesh, inst.poses) for label, inst in zip(labels, base.instances)]
    rng = np.random.default_rng(7)
    box = trimesh.creation.box([0.05, 0.05, 0.05])
    textured = Mesh(box.vertices, box.faces, uv=rng.random((8, 2)), texture=rng.integers(0, 256, (4, 4, 3)))
    instances.append(Instance("tile 7", "static", textured, np.repeat(make_pose(t=[0, 0.5, 0.025])[None], 2, 0)))
    scene = base.with_instances(instances)
    path = to_urdf(scene, tmp_path / "out", hulls=scene_hulls(scene, "hull"))
    out = path.parent.resolve()
    names = _names(path)
    assert sorted(names) == sorted(scene.labels) and len(set(names.values())) == len(labels) + 1
    assert not {"world", "scene"} & set(names.values())
    for f in out.rglob("*"):
        assert f.resolve().is_relative_to(out) and f.name.isascii()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    for f in out.glob("*.urdf"):
        assert subprocess.run(["check_urdf", str(f)], capture_output=True).returncode == 0, f.name
    urdf = yourdfpy.URDF.load(str(path))
    for inst in scene.instances:
        np.testing.assert_allclose(urdf.get_transform(names[inst.label], "world"), inst.poses[0], atol=1e-5)
    tile = urdf.scene.geometry[f"{names['tile 7']}_visual"]
    np.testing.assert_array_equal(np.asarray(tile.visual.material.image)[:, :, :3], textured.texture)
    from ovow._mujoco import import_mujoco

    mujoco = import_mujoco()
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nbody == 1 + len(labels) + 1


def test_bad_frame_and_missing_hulls(tmp_path):
    scene = toy_scene(n_frames=2, motion="static", n_objects=1)
    hulls = scene_hulls(scene, "hull")
    with pytest.raises(ExportError, match="out of range"):
        to_urdf(scene, tmp_path / "a", frame=2, hulls=hulls)
    with pytest.raises(ExportError, match="no collision hulls"):
        to_urdf(scene, tmp_path / "b", hulls={})
    assert list(tmp_path.iterdir()) == []


def test_rpy_round_trip_including_gimbal_lock():
    rng = np.random.default_rng(8)
    rotations = [*Rotation.random(20, random_state=9).as_matrix(), Rotation.from_euler("y", np.pi / 2).as_matrix()]
    for R in rotations:
        pose = make_pose(R, rng.normal(size=3))
        xyz, rpy = pose_to_xyz_rpy(pose)
        rebuilt = make_pose(Rotation.from_euler("xyz", rpy).as_matrix(), xyz)
        # URDF's own reading of rpy: R = Rz(yaw) Ry(pitch) Rx(roll)
        r, p, y = rpy
        Rz = Rotation.from_euler("z", y).as_matrix()
        Ry = Rotation.from_euler("y", p).as_matrix()
        Rx = Rotation.from_euler("x", r).as_matrix()
        np.testing.assert_allclose(Rz @ Ry @ Rx, R, atol=1e-12)
        np.testing.assert_allclose(rebuilt, pose, atol=1e-12)
