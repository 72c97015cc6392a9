"""Physics-grounded assembly (ovow.physics.assemble): ground, contact, support, smoothing, CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from ovow.cli import main
from ovow.errors import AssemblyError, OvowError
from ovow.physics.assemble import assemble, shift_z, smooth_corrections
from ovow.physics.config import AssemblyConfig
from ovow.scene import Camera, Instance, Mesh, Motion, Scene, invert_se3, make_pose
from ovow.synth.toy import look_at, toy_scene


def _moved(scene: Scene, T: np.ndarray) -> Scene:
    """The whole world (objects and camera) moved rigidly by T (4, 4); the ground still claims z = 0."""
    instances = [dataclasses.replace(inst, poses=T @ inst.poses) for inst in scene.instances]
    camera = dataclasses.replace(scene.camera, world_to_camera=scene.camera.world_to_camera @ invert_se3(T))
    return dataclasses.replace(scene, instances=tuple(instances), camera=camera)


def _bottom(scene: Scene, label: str, t: int = 0) -> float:
    return float(scene.world_vertices(label, t)[:, 2].min())


def _tilt(degrees: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0, 2 * np.pi)
    R = Rotation.from_rotvec(np.radians(degrees) * np.array([np.cos(heading), np.sin(heading), 0.0])).as_matrix()
    return make_pose(R, rng.uniform(-0.2, 0.2, 3))


def _box(size, colour=(200, 80, 80, 255)) -> Mesh:
    m = trimesh.creation.box(size)
    return Mesh(m.vertices, m.faces, vertex_colors=np.tile(colour, (len(m.vertices), 1)))


def _stack_scene(offset: float, n_frames: int = 3) -> Scene:
    """A wide box with a small box on it (raised by ``offset``), and two boxes on the ground beside it."""
    parts = [
        ("base_0", (0.24, 0.24, 0.06), (0.0, 0.0, 0.03)),
        ("top_1", (0.08, 0.08, 0.08), (0.02, -0.01, 0.06 + 0.04 + offset)),
        ("box_2", (0.1, 0.1, 0.1), (0.35, 0.0, 0.05)),
        ("box_3", (0.12, 0.08, 0.05), (-0.3, 0.1, 0.025)),
    ]
    instances = [
        Instance(label, Motion.STATIC, _box(size), np.repeat(make_pose(t=pos)[None], n_frames, axis=0))
        for label, size, pos in parts
    ]
    K = np.array([[150.0, 0, 63.5], [0, 150.0, 63.5], [0, 0, 1]])
    camera = Camera.static(K, n_frames, 128, 128, world_to_camera=look_at([0.0, -0.8, 0.7], [0.0, 0.0, 0.0]))
    return Scene(tuple(instances), camera)


@pytest.fixture(scope="module")
def toy():
    return toy_scene(n_frames=6, n_objects=4, seed=3)


def test_ground_truth_scene_is_left_in_place(toy):
    out = assemble(toy)
    rec = out.meta["assembly"]
    assert out.ground.is_aligned
    assert rec["ground"]["source"] == "objects"
    assert rec["ground"]["tilt_deg"] < 0.2
    eps = rec["tolerances_m"]["eps"]
    for inst in toy.instances:
        assert abs(_bottom(out, inst.label) - _bottom(toy, inst.label)) < eps
        assert rec["objects"][inst.label]["support"] == "ground"
    assert set(rec["config"]) == {f.name for f in dataclasses.fields(AssemblyConfig)}


def test_lifted_and_sunk_static_objects_come_to_the_ground(toy):
    lifted, sunk = toy.labels[1], toy.labels[2]
    scene = shift_z(toy, {lifted: 0.04, sunk: -0.02})
    out = assemble(scene)
    rec = out.meta["assembly"]
    eps = rec["tolerances_m"]["eps"]
    # eq. 12 stops a floating object at +eps and a penetrating one at -eps
    assert _bottom(out, lifted) == pytest.approx(eps, abs=1e-3)
    assert _bottom(out, sunk) == pytest.approx(-eps, abs=1e-3)
    # the corrections are measured in the new world, whose ground the perturbed objects move by mm
    assert rec["objects"][lifted]["drop_m"] == pytest.approx(0.04 - eps, abs=3e-3)
    assert rec["objects"][sunk]["lift_m"] == pytest.approx(0.02 - eps, abs=3e-3)
    assert rec["objects"][lifted]["gap_before_m"] == pytest.approx(0.04, abs=3e-3)
    # static pose locking: one pose for every frame
    for label in (lifted, sunk):
        poses = out.instance(label).poses
        assert np.abs(poses - poses[:1]).max() == 0


def test_delta_max_caps_static_settling_when_asked(toy):
    label = toy.labels[1]
    scene = shift_z(toy, {label: 0.05})
    out = assemble(scene, cap_static=True, n_asm=1)
    cap = out.meta["assembly"]["tolerances_m"]["delta_max"]
    assert out.meta["assembly"]["objects"][label]["drop_m"] == pytest.approx(cap, rel=1e-6)
    assert _bottom(out, label) == pytest.approx(0.05 - cap, abs=3e-3)  # the ground estimate moves by ~1 mm


def test_tilted_world_is_realigned_with_the_camera(toy):
    T = _tilt(8.0, seed=1)
    scene = _moved(toy, T)
    out = assemble(scene)
    assert out.meta["assembly"]["ground"]["tilt_deg"] == pytest.approx(8.0, abs=0.3)
    eps = out.meta["assembly"]["tolerances_m"]["eps"]
    for inst in toy.instances:
        assert abs(_bottom(out, inst.label) - _bottom(toy, inst.label)) < eps + 1e-3
    # the camera moved with the world: every object sits where the camera saw it
    for label in toy.labels:
        seen_before = scene.camera.world_to_camera[0] @ scene.instance(label).poses[0]
        seen_after = out.camera.world_to_camera[0] @ out.instance(label).poses[0]
        assert np.abs(seen_before - seen_after).max() < 2e-3


def test_camera_looking_straight_down(toy):
    # the floor normal lies along the optical axis: the image's up direction cannot give its sign
    E = np.repeat(look_at([0.0, 0.0, 1.2], [0.0, 0.0, 0.0])[None], toy.n_frames, axis=0)
    overhead = toy.replace(camera=dataclasses.replace(toy.camera, world_to_camera=E))
    scene = _moved(overhead, _tilt(6.0, seed=4))
    out = assemble(scene)
    assert out.meta["assembly"]["ground"]["tilt_deg"] == pytest.approx(6.0, abs=0.3)
    assert out.camera.centers[0, 2] > 1.0  # the camera ends up above the floor
    for inst in toy.instances:
        assert abs(_bottom(out, inst.label) - _bottom(toy, inst.label)) < 3e-3


def test_scene_cloud_gives_the_ground(toy):
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-0.5, 0.5, (4000, 2)), rng.normal(0, 5e-4, 4000)])
    objects = np.concatenate([inst.world_vertices(0) for inst in toy.instances])
    T = _tilt(6.0, seed=2)
    cloud = np.concatenate([floor, objects]) @ T[:3, :3].T + T[:3, 3]
    out = assemble(_moved(toy, T), cloud=cloud)
    assert out.meta["assembly"]["ground"]["source"] == "cloud"
    assert out.meta["assembly"]["ground"]["tilt_deg"] == pytest.approx(6.0, abs=0.3)
    for inst in toy.instances:
        assert abs(_bottom(out, inst.label)) < 5e-3


@pytest.mark.parametrize("offset", [0.015, -0.012])
def test_stacked_object_rests_on_its_support(offset):
    out = assemble(_stack_scene(offset))
    rec = out.meta["assembly"]
    eps = rec["tolerances_m"]["eps"]
    assert rec["objects"]["top_1"]["support"] == "base_0"
    base_top = float(out.world_vertices("base_0", 0)[:, 2].max())
    assert _bottom(out, "top_1") - base_top == pytest.approx(np.sign(offset) * eps, abs=1e-3)
    assert rec["objects"]["base_0"]["support"] == "ground"


def test_dropped_object_stops_on_the_surface_below():
    # raised far beyond tau_contact above its support: the drop must stop on the base, not pass through it
    out = assemble(_stack_scene(0.08))
    assert out.meta["assembly"]["objects"]["top_1"]["support"] == "base_0"
    assert _bottom(out, "top_1") > float(out.world_vertices("base_0", 0)[:, 2].max())


def _noisy_mover(toy: Scene, sigma: float, seed: int = 0) -> tuple[Scene, str]:
    mover = next(inst.label for inst in toy.instances if inst.motion == Motion.RIGID)
    noise = np.random.default_rng(seed).normal(0.0, sigma, toy.n_frames)
    return shift_z(toy, {mover: noise}), mover


def _jitter(scene: Scene, label: str) -> float:
    """RMS second difference (m) of the object's height over frames."""
    z = scene.instance(label).poses[:, 2, 3]
    return float(np.sqrt(np.mean(np.diff(z, 2) ** 2)))


def test_rigid_corrections_are_smoothed_without_penetrating():
    toy = toy_scene(n_frames=40, n_objects=3, seed=5)
    scene, mover = _noisy_mover(toy, sigma=0.004)
    # ground="scene": the toy ground is exact, so only the contact step is under test
    smooth = assemble(scene, ground="scene")
    per_frame = assemble(scene, smooth_lambda=0.0, ground="scene")
    eps = smooth.meta["assembly"]["tolerances_m"]["eps"]
    assert _jitter(smooth, mover) < 0.5 * _jitter(per_frame, mover)
    assert _jitter(smooth, mover) < 0.2 * _jitter(scene, mover)
    bottoms = np.array([_bottom(smooth, mover, t) for t in range(toy.n_frames)])
    assert bottoms.min() >= -eps - 2e-4  # the smoothing never sinks a frame below eps
    rec = smooth.meta["assembly"]["objects"][mover]
    assert rec["frames_lifted"] + rec["frames_dropped"] > 0


def test_constant_offset_of_a_mover_is_removed_whole():
    toy = toy_scene(n_frames=12, n_objects=3, seed=6)
    mover = next(inst.label for inst in toy.instances if inst.motion == Motion.RIGID)
    # beyond delta_max: an offset, not a flight. ground="scene": with three objects a plane
    # through all three bottoms is as good a floor as z = 0, and only the offset is under test
    out = assemble(shift_z(toy, {mover: 0.045}), ground="scene")
    rec = out.meta["assembly"]["objects"][mover]
    eps = out.meta["assembly"]["tolerances_m"]["eps"]
    assert rec["offset_m"] == pytest.approx(0.045 - eps, abs=1e-3)
    z_in = toy.instance(mover).poses[:, 2, 3]
    z_out = out.instance(mover).poses[:, 2, 3]
    assert np.abs(z_out - z_in).max() < 3e-3
    assert _jitter(out, mover) < 1e-6
    # with the paper's per-frame cap only, it stays in the air
    capped = assemble(shift_z(toy, {mover: 0.045}), offset_movers=False, n_asm=1, ground="scene")
    assert _bottom(capped, mover) > 0.02


@pytest.mark.parametrize("seed", range(4))
def test_smooth_corrections_respect_the_bound(seed):
    rng = np.random.default_rng(seed)
    target = rng.normal(0.0, 0.01, 50)
    lower = target - np.abs(rng.normal(0.0, 0.005, 50))
    tight = rng.random(50) < 0.3  # frames where the bound is the target itself (penetration)
    lower[tight] = target[tight]
    z = rng.normal(0.0, 0.003, 50)
    contact = rng.random(50) < 0.8
    x = smooth_corrections(target, lower, 10.0, z, contact)
    assert (x >= lower - 1e-12).all()
    # the active-set solution is the optimum bounded least squares (BVLS) finds
    rows = [t for t in range(48) if contact[t : t + 3].all()]
    D2 = np.zeros((len(rows), 50))
    for k, t in enumerate(rows):
        D2[k, t : t + 3] = [1.0, -2.0, 1.0]
    A = np.vstack([np.eye(50), np.sqrt(10.0) * D2])
    b = np.concatenate([target, -np.sqrt(10.0) * D2 @ z])
    ref = lsq_linear(A, b, bounds=(np.minimum(lower, target), np.inf), method="bvls").x
    assert np.abs(x - ref).max() < 1e-9
    smooth = smooth_corrections(target, lower, 10.0)
    assert np.abs(np.diff(smooth, 2)).mean() < np.abs(np.diff(target, 2)).mean()
    const = smooth_corrections(np.full(20, 0.01), np.full(20, -1.0), 10.0)
    assert np.allclose(const, 0.01, atol=1e-8)


def test_input_scene_is_not_changed(toy):
    before = [inst.poses.copy() for inst in toy.instances]
    assemble(shift_z(toy, {toy.labels[1]: 0.03}))
    for inst, poses in zip(toy.instances, before):
        assert np.array_equal(inst.poses, poses)


def test_overrides_and_errors(toy):
    out = assemble(toy, eps=0.004, n_asm=3)
    assert out.meta["assembly"]["config"]["eps"] == 0.004
    assert out.meta["assembly"]["config"]["n_asm"] == 3
    with pytest.raises(OvowError, match="valid options"):
        assemble(toy, epsilon=0.1)
    with pytest.raises(OvowError, match="p_bot"):
        AssemblyConfig(p_bot=2.0)
    with pytest.raises(AssemblyError, match="no instances"):
        assemble(toy.with_instances([]))
    with pytest.raises(AssemblyError, match=r"\(N, 3\)"):
        assemble(toy, cloud=np.zeros((10, 2)))
    kept = assemble(_moved(toy, _tilt(7.0, seed=3)), ground="scene")
    assert kept.meta["assembly"]["ground"]["source"] == "scene"
    assert kept.meta["assembly"]["ground"]["tilt_deg"] == 0.0


def test_cli_assemble_writes_the_bundle_and_reports(tmp_path, toy, capsys):
    src = tmp_path / "in"
    shift_z(toy, {toy.labels[1]: 0.03}).save(src)
    np.save(tmp_path / "cloud.npy", np.concatenate([inst.world_vertices(0) for inst in toy.instances]))
    assert main(["assemble", str(src), "-o", str(tmp_path / "out"), "--eps", "0.003", "--cloud", str(tmp_path / "cloud.npy")]) == 0
    printed = capsys.readouterr().out
    assert f"{toy.labels[1]}: on ground" in printed and "dropped" in printed
    from ovow import load

    out = load(tmp_path / "out")
    assert out.meta["assembly"]["config"]["eps"] == 0.003
    assert out.meta["assembly"]["ground"]["source"] == "cloud"
    assert main(["inspect", str(tmp_path / "out")]) == 0
    assert "assembly:" in capsys.readouterr().out
    assert main(["assemble", str(tmp_path / "missing")]) == 2
    assert main(["assemble", str(src), "--cloud", str(tmp_path / "nope.ply")]) == 2


def test_lighting_turns_with_the_world():
    """The key light keeps its direction relative to the objects when the ground is aligned."""
    from ovow.physics.ground import alignment, apply_alignment
    from ovow.scene import Ground, Lighting
    from ovow.synth.toy import toy_scene

    scene = toy_scene(n_frames=2)
    tilted = Ground(normal=[0.0, -1.0, 0.2], offset=0.3)
    env = np.random.default_rng(0).random((16, 32, 3)).astype(np.float32)
    scene = dataclasses.replace(scene, ground=tilted, lighting=Lighting(environment=env, sun_direction=[0.0, -1.0, 0.0]))
    T = alignment(tilted)
    out = apply_alignment(scene, T)
    np.testing.assert_allclose(out.lighting.sun_direction, T[:3, :3] @ [0.0, -1.0, 0.0], atol=1e-12)
    assert out.lighting.environment.shape == env.shape
    assert out.ground.is_aligned


def test_lifted_object_beside_a_neighbour_drops_to_the_ground():
    """A corner over a touching neighbour's edge does not hold a lifted object up (perturbed case 32)."""
    from ovow.synth import SynthConfig, compose

    scene = compose(SynthConfig(seed=32, motion="static", layout="touching", n_frames=4, size=64))
    label = "cone_4"
    lifted = assemble(shift_z(scene, {label: 0.0194}))
    inst = next(i for i in lifted.instances if i.label == label)
    assert inst.world_vertices(0)[:, 2].min() < 0.003  # back on the ground, not resting on the neighbour's edge
