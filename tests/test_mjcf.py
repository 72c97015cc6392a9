"""MJCF export reloaded in MuJoCo and compared by meaning: objects, poses per keyframe, meshes, mass, inertia."""

from __future__ import annotations

import dataclasses
import re
import warnings

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ovow import Instance, Mesh
from ovow.errors import ExportError
from ovow.export.flex import FlexConfig
from ovow.export.inertia import mass_properties
from ovow.export.mjcf import MjcfConfig, build_spec, load_mujoco, to_mjcf
from ovow.scene import make_pose
from ovow.synth.toy import toy_scene


def _load(path) -> mujoco.MjModel:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # MuJoCo compiler warnings come as Python warnings
        return mujoco.MjModel.from_xml_path(str(path))


def _tensor(model, bid: int) -> np.ndarray:
    R = Rotation.from_quat(model.body_iquat[bid], scalar_first=True).as_matrix()
    return R @ np.diag(model.body_inertia[bid]) @ R.T


def _geom_world_vertices(model, data, gid: int) -> np.ndarray:
    mid = model.geom_dataid[gid]
    start, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
    v = model.mesh_vert[start : start + n].astype(np.float64)
    return v @ data.geom_xmat[gid].reshape(3, 3).T + data.geom_xpos[gid]


def _squash_scene(n_frames: int = 6):
    """The toy rigid scene plus an icosphere that squashes (an affine map) while rising."""
    base = toy_scene(n_frames, "rigid", 2, seed=3)
    ico = trimesh.creation.icosphere(2, 0.05)
    scales = [np.array([1 / np.sqrt(s), 1 / np.sqrt(s), s]) for s in 1 - 0.3 * np.linspace(0, 1, n_frames)]
    verts = np.array([ico.vertices * s for s in scales])
    poses = np.array([make_pose(t=[0.0, 0.0, 0.06 + 0.01 * t]) for t in range(n_frames)])
    ball = Instance("ball_2", "deformable", Mesh(ico.vertices, ico.faces), poses, vertices=verts)
    return base.with_instances([*base.instances, ball]), scales


@pytest.fixture(scope="module")
def rigid_export(tmp_path_factory):
    scene = toy_scene(6, "rigid", 4, seed=1)
    out = tmp_path_factory.mktemp("mjcf") / "out"
    path = to_mjcf(scene, out, cache_dir=tmp_path_factory.mktemp("cache"))
    return scene, out, path


def test_rigid_round_trip(rigid_export):
    scene, out, path = rigid_export
    model = _load(path)
    data = mujoco.MjData(model)
    assert model.nkey == scene.n_frames
    assert [model.key(k).name for k in range(model.nkey)] == [f"frame_{t:04d}" for t in range(scene.n_frames)]
    for t in range(scene.n_frames):
        mujoco.mj_resetDataKeyframe(model, data, t)
        mujoco.mj_forward(model, data)
        assert data.time == pytest.approx(t / scene.fps)
        for inst in scene.instances:
            bid = model.body(inst.label).id
            pose = inst.poses[t]
            np.testing.assert_allclose(data.xpos[bid], pose[:3, 3], atol=1e-5)
            np.testing.assert_allclose(data.xmat[bid].reshape(3, 3), pose[:3, :3], atol=1e-5)
            visual = model.geom(f"{inst.label}_visual").id
            np.testing.assert_allclose(_geom_world_vertices(model, data, visual), inst.world_vertices(t), atol=1e-5)


def test_mass_inertia_and_geom_roles(rigid_export):
    scene, _, path = rigid_export
    model = _load(path)
    for inst in scene.instances:
        bid = model.body(inst.label).id
        props = mass_properties(inst)
        assert model.body_mass[bid] == pytest.approx(props.mass, rel=1e-9)
        np.testing.assert_allclose(model.body_ipos[bid], props.com, atol=1e-9)
        np.testing.assert_allclose(_tensor(model, bid), props.inertia, rtol=1e-6, atol=1e-12)
        assert model.jnt_type[model.body_jntadr[bid]] == mujoco.mjtJoint.mjJNT_FREE
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]
        visual = [g for g in geoms if model.geom_group[g] == 2]
        hulls = [g for g in geoms if model.geom_group[g] == 3]
        assert len(visual) == 1 and len(hulls) >= 1
        assert model.geom_contype[visual[0]] == 0 and model.geom_conaffinity[visual[0]] == 0
        assert all(model.geom_contype[g] == 1 for g in hulls)
        assert model.geom_friction[hulls[0], 0] == pytest.approx(inst.friction)


def test_velocities_and_stability(rigid_export):
    scene, _, path = rigid_export
    model = _load(path)
    data = mujoco.MjData(model)
    mover = scene.instances[0]  # slides 0.1 m along +X and turns 0.3 rad about Z over the video
    mujoco.mj_resetDataKeyframe(model, data, 2)
    adr = model.jnt_dofadr[model.body_jntadr[model.body(mover.label).id]]
    duration = (scene.n_frames - 1) / scene.fps
    np.testing.assert_allclose(data.qvel[adr : adr + 3], [0.1 / duration, 0, 0], atol=1e-9)
    np.testing.assert_allclose(data.qvel[adr + 3 : adr + 6], [0, 0, 0.3 / duration], atol=1e-9)
    data.qvel[:] = 0
    for _ in range(1000):
        mujoco.mj_step(model, data)
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    for inst in scene.instances:
        z0 = inst.poses[2][2, 3]
        assert abs(data.xpos[model.body(inst.label).id][2] - z0) < 0.01  # rests on the ground, does not sink


def test_paths_relative_and_output_deterministic(rigid_export, tmp_path):
    scene, out, path = rigid_export
    xml = path.read_text()
    files = re.findall(r'file="([^"]+)"', xml)
    assert files and all(not f.startswith("/") and ".." not in f for f in files)
    assert all((out / "assets" / f).is_file() for f in files)
    again = to_mjcf(scene, tmp_path / "again", cache_dir=tmp_path / "cache")
    for f in sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file() and p.name != "export_report.json"):
        assert (again.parent / f).read_bytes() == (out / f).read_bytes(), f


def test_fix_static_welds_static_only(tmp_path):
    scene = toy_scene(3, "rigid", 3)
    model, data = load_mujoco(scene, fix_static=True, cache_dir=tmp_path)
    for inst in scene.instances:
        njnt = model.body_jntnum[model.body(inst.label).id]
        assert njnt == (1 if inst.motion == "rigid" else 0)
        np.testing.assert_allclose(data.xpos[model.body(inst.label).id], inst.poses[0][:3, 3], atol=1e-9)


def test_load_mujoco_starts_at_frame(tmp_path):
    scene = toy_scene(5, "rigid", 2)
    model, data = load_mujoco(scene, frame=-1, cache_dir=tmp_path)
    np.testing.assert_allclose(data.xpos[model.body("box_0").id], scene.instances[0].poses[-1][:3, 3], atol=1e-12)


def test_hostile_labels(tmp_path):
    scene = toy_scene(2, "rigid", 5)
    labels = ['<a "b">', "Ñandú 日本", "x" * 200, "a b", "a-b"]
    scene = scene.with_instances([Instance(lbl, i.motion, i.mesh, i.poses) for lbl, i in zip(labels, scene.instances)])
    out = tmp_path / "out"
    path = to_mjcf(scene, out, cache_dir=tmp_path / "cache")
    assert all(out in p.resolve().parents for p in out.rglob("*"))
    model = _load(path)
    import json

    names = json.loads((out / "export_report.json").read_text())["mjcf"]["names"]
    assert sorted(names) == sorted(labels) and len(set(names.values())) == len(labels)
    for inst in scene.instances:
        bid = model.body(names[inst.label]).id
        np.testing.assert_allclose(model.body_pos[bid], inst.poses[0][:3, 3], atol=1e-12)


def test_failure_leaves_nothing(tmp_path):
    with pytest.raises(ExportError, match="out of range"):
        to_mjcf(toy_scene(2, "static", 1), tmp_path / "out", frame=5, cache_dir=tmp_path / "cache")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] in ([], ["cache"])


@pytest.fixture(scope="module")
def tet_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("tets")  # shared so pytetwild runs once for both dof options


@pytest.mark.parametrize("dof", ["trilinear", pytest.param("quadratic", marks=pytest.mark.slow)])
def test_deformable_flex_round_trip(tmp_path, tet_cache, dof):
    scene, scales = _squash_scene()
    out = tmp_path / "out"
    config = MjcfConfig(flex=FlexConfig(dof=dof))
    path = to_mjcf(scene, out, cache_dir=tet_cache, config=config)
    model = _load(path)
    data = mujoco.MjData(model)
    assert model.nflex == 1 and model.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    ball = scene.instance("ball_2")
    bid = model.body("ball_2").id
    nodes = [b for b in range(model.nbody) if model.body_parentid[b] == bid]
    assert sum(model.body_mass[nodes]) == pytest.approx(ball.effective_mass(), rel=1e-5)
    _, report = build_spec(scene, cache_dir=tet_cache, config=config)
    assert report["deformables"]["ball_2"]["n_tets"] > 0 and report["deformables"]["ball_2"]["dof"] == dof
    assert model.nq == 2 * 7 + 3 * (5**3 if dof == "quadratic" else 3**3)
    rest = None
    for t in range(scene.n_frames):
        mujoco.mj_resetDataKeyframe(model, data, t)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.xpos[bid], ball.poses[t][:3, 3], atol=1e-9)
        if rest is None:  # flex points at frame 0, undone to the template shape
            rest = (data.flexvert_xpos - ball.poses[0][:3, 3]) / scales[0]
        # an affine squash is reproduced exactly by the trilinear nodes
        np.testing.assert_allclose(data.flexvert_xpos, rest * scales[t] + ball.poses[t][:3, 3], atol=1e-5)
    with np.load(out / "deformation.npz") as recorded:
        np.testing.assert_array_equal(recorded["ball_2/vertices"], ball.vertices)
    assert 'data="deformation.npz"' in path.read_text()
    mujoco.mj_resetDataKeyframe(model, data, 0)
    data.qvel[:] = 0
    for _ in range(1000):
        mujoco.mj_step(model, data)
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert data.flexvert_xpos[:, 2].min() > -0.005


def test_textures_and_vertex_colours_reach_mujoco(tmp_path):
    scene = toy_scene(2, "static", 2)
    box, ball = scene.instances
    rng = np.random.default_rng(0)
    # a textured box (uv per vertex) and a ball coloured red above the equator, blue below
    texture = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    uv = rng.uniform(0, 1, (len(box.mesh.vertices), 2))
    textured = Mesh(box.mesh.vertices, box.mesh.faces, uv=uv, texture=texture)
    colours = np.where(ball.mesh.vertices[:, 2:3] > 0, [[255, 0, 0, 255]], [[0, 0, 255, 255]]).astype(np.uint8)
    coloured = Mesh(ball.mesh.vertices, ball.mesh.faces, vertex_colors=colours)
    scene = scene.with_instances([Instance(box.label, "static", textured, box.poses),
                                  Instance(ball.label, "static", coloured, ball.poses)])
    model = _load(to_mjcf(scene, tmp_path / "out", cache_dir=tmp_path / "cache"))
    assert model.ntex == 2
    mesh_id = model.geom_dataid[model.geom(f"{ball.label}_visual").id]
    tex_id = model.mat_texid[model.geom_matid[model.geom(f"{ball.label}_visual").id], mujoco.mjtTextureRole.mjTEXROLE_RGB]
    h, w = model.tex_height[tex_id], model.tex_width[tex_id]
    image = model.tex_data[model.tex_adr[tex_id] : model.tex_adr[tex_id] + h * w * 3].reshape(h, w, 3)
    tc = model.mesh_texcoord[model.mesh_texcoordadr[mesh_id] :][: model.mesh_texcoordnum[mesh_id]]
    face_tc = model.mesh_facetexcoord[model.mesh_faceadr[mesh_id] :][: model.mesh_facenum[mesh_id]]
    face_colour = np.round(colours[coloured.faces, :3].mean(axis=1))
    for f in range(0, len(face_tc), 7):
        u, v = tc[face_tc[f, 0]]
        np.testing.assert_array_equal(image[int(v * h), int(u * w)], face_colour[f])
    textured_mesh = model.geom_dataid[model.geom(f"{box.label}_visual").id]
    assert model.mesh_texcoordnum[textured_mesh] == len(uv)


def test_multi_hull_body_is_one_body_with_its_mass(tmp_path):
    t = trimesh.creation.torus(0.08, 0.025, major_sections=24, minor_sections=10)
    scene = toy_scene(2, "static", 1)
    torus = Mesh(t.vertices, t.faces)
    lift = make_pose(t=[0.0, 0.0, 0.025])
    scene = scene.with_instances([Instance("torus_0", "static", torus, np.stack([lift, lift]))])
    model = _load(to_mjcf(scene, tmp_path / "out", collision="fast", cache_dir=tmp_path / "cache"))
    bid = model.body("torus_0").id
    hulls = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid and model.geom_group[g] == 3]
    assert len(hulls) > 2  # the hole is kept: hull count follows the shape
    # overlapping hulls add no mass: the body has the torus's mass, not the hulls' sum
    assert model.body_mass[bid] == pytest.approx(500.0 * torus.volume, rel=1e-9)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    for _ in range(1000):
        mujoco.mj_step(model, data)
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert abs(data.xpos[bid][2] - 0.025) < 0.005


def test_exported_camera_has_the_input_intrinsics(tmp_path):
    """The file alone (no ovow at load time) renders objects where the input K projects them."""
    from ovow._mujoco import import_mujoco, make_renderer
    from ovow.scene import Camera

    base = toy_scene(2, "static", 3, seed=2, size=96)
    K = base.camera.K.copy()
    K[:, 0, 2] += 9.0  # off-centre principal point and unequal focal lengths: fovy alone cannot express them
    K[:, 1, 2] -= 6.0
    K[:, 0, 0] *= 1.1
    cam = Camera(K, base.camera.world_to_camera, base.camera.width, base.camera.height)
    scene = dataclasses.replace(base, camera=cam)
    path = to_mjcf(scene, tmp_path / "cam", collision="hull", cache_dir=False)
    mujoco = import_mujoco(render=True)
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    with make_renderer(model, cam.height, cam.width) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="video")
        seg = renderer.render()
    for inst in scene.instances:
        uv, _ = cam.project(inst.world_vertices(0).mean(axis=0, keepdims=True), 0)
        u, v = np.round(uv[0]).astype(int)
        geom_ids = seg[max(v - 1, 0): v + 2, max(u - 1, 0): u + 2, 0]
        bodies = {model.geom_bodyid[g] for g in geom_ids.ravel() if g >= 0}
        assert model.body(inst.label).id in bodies, f"{inst.label} not rendered at ({u}, {v})"


def test_two_deformables_beside_rigid_meshes(tmp_path):
    """Every flex compiles and keeps its own nodes when the scene also holds rigid meshes."""
    scene, _ = _squash_scene(4)
    ball = next(inst for inst in scene.instances if inst.label == "ball_2")
    other = dataclasses.replace(ball, label="ball_3", poses=ball.poses @ make_pose(t=[0.25, 0.2, 0.0]))
    scene = scene.with_instances([*scene.instances, other])
    model, _ = load_mujoco(scene, collision="hull", cache_dir=tmp_path)
    assert model.nflex == 2 and not any(model.mesh(i).name.endswith("__tets") for i in range(model.nmesh))
    assert model.nkey == 4
