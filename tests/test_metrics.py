"""Known-answer tests of ovow.bench metrics: identical scenes, a 5 cm shift, a 1.3x scale,
a missing object, a global rigid transform, rotation and deformation errors, PL."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ovow.bench.boxes import aabb_as_box, aabb_union_iou, box_union_iou, gravity_frame
from ovow.bench.metrics import BenchError, MetricsConfig, eval_frames, evaluate, in_camera0
from ovow.bench.shapes import Solid, solid_iou
from ovow.scene import Camera, Ground, Instance, Mesh, Scene, make_pose
from ovow.surfaces import symmetry_axis, symmetry_rotations
from ovow.synth.toy import look_at, toy_scene

T_FRAMES = 5
COLOUR = np.array([200, 100, 50, 255], np.uint8)


def _box_mesh(extents, colour=COLOUR) -> Mesh:
    import trimesh

    box = trimesh.creation.box(extents)
    return Mesh(box.vertices, box.faces, vertex_colors=np.tile(colour, (len(box.vertices), 1)))


def _camera(n_frames: int, size: int = 96) -> Camera:
    K = np.array([[size * 1.2, 0, (size - 1) / 2], [0, size * 1.2, (size - 1) / 2], [0, 0, 1.0]])
    # looking along +Y: the gravity frame's axes are the world's, so boxes stay axis-aligned
    return Camera.static(K, n_frames, size, size, world_to_camera=look_at([0.0, -0.8, 0.6], [0.0, 0.0, 0.05]))


def box_scene(n_objects: int = 3, *, moving: bool = True, n_frames: int = T_FRAMES) -> Scene:
    """Cubes of 10 cm on z = 0, 25 cm apart along X; with ``moving`` the first slides along +Y."""
    instances = []
    for i in range(n_objects):
        poses = np.repeat(make_pose(t=[0.25 * (i - 1), 0.0, 0.05])[None], n_frames, axis=0)
        motion = "static"
        if moving and i == 0:
            motion = "rigid"
            poses[:, 1, 3] = np.linspace(0.0, 0.1, n_frames)
        instances.append(Instance(f"cube_{i}", motion, _box_mesh([0.1, 0.1, 0.1]), poses))
    return Scene(tuple(instances), _camera(n_frames))


def moved(scene: Scene, T: np.ndarray) -> Scene:
    """The scene with its whole world moved by T (objects, camera and ground): nothing physical changes."""
    instances = [dataclasses.replace(inst, poses=T @ inst.poses) for inst in scene.instances]
    camera = dataclasses.replace(scene.camera, world_to_camera=scene.camera.world_to_camera @ np.linalg.inv(T))
    normal = T[:3, :3] @ scene.ground.normal
    ground = Ground(normal, scene.ground.offset - normal @ T[:3, 3])
    return dataclasses.replace(scene, instances=tuple(instances), camera=camera, ground=ground)


def scaled(scene: Scene, s: float) -> Scene:
    return scene.with_instances(
        [dataclasses.replace(inst, mesh=inst.mesh.with_vertices(inst.mesh.vertices * s)) for inst in scene.instances]
    )


def shifted(scene: Scene, offset) -> Scene:
    return scene.with_instances(
        [dataclasses.replace(inst, poses=make_pose(t=offset) @ inst.poses) for inst in scene.instances]
    )


# --------------------------------------------------------------------------- known answers


def test_identical_scenes_score_perfectly():
    scene = toy_scene(n_frames=6, motion="rigid", n_objects=4, seed=3)
    m = evaluate(scene, scene)
    for key in ("scene_iou_aabb", "scene_iou_obb", "object_iou", "fscore_1cm", "fscore_2cm", "fscore_5cm", "motion_acc"):
        assert m[key] == pytest.approx(1.0, abs=1e-12), key
    assert m["chamfer_l2"] == pytest.approx(0.0, abs=1e-9) and m["trans_err_cm"] == 0.0 and m["count_err"] == 0.0
    assert m["rot_err_deg"] == pytest.approx(0.0, abs=1e-4)
    assert m["pl"] == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(m["vertex_err_cm"])  # no deformable object: does not apply


def test_the_same_surface_meshed_anew_scores_far_below_the_chamfer_target():
    import trimesh

    gt = box_scene(2)
    # the same cubes with every face split in four: the same surface, other surface samples
    fine = []
    for inst in gt.instances:
        v, f = trimesh.remesh.subdivide(inst.mesh.vertices, inst.mesh.faces)
        fine.append(dataclasses.replace(inst, mesh=Mesh(v, f, vertex_colors=np.tile(COLOUR, (len(v), 1)))))
    m = evaluate(gt, gt.with_instances(fine), config=MetricsConfig(surface_samples=2000))
    # samples are measured to the other surface, not to its samples: no floor (two samplings of a 10 cm cube
    # lie 0.09 cm^2 apart at 2000 samples, more than half of issue 6's 4 mm RMS target, 0.16 cm^2)
    assert m["chamfer_l2"] < 1e-6, m["chamfer_l2"]
    assert m["fscore_1cm"] == pytest.approx(1.0)
    # ... and a surface 2 mm off scores its 2 mm
    off = evaluate(gt, shifted(gt.with_instances(fine), [0.0, 0.0, 0.002]))
    assert off["chamfer_l2"] < 0.04 + 1e-6  # at most (2 mm)^2, faces parallel to the shift are not off at all


def test_shift_of_5cm():
    gt = box_scene(2)
    m = evaluate(gt, shifted(gt, [0.05, 0.0, 0.0]))
    # two 10 cm cubes each overlapping its copy over 5 of 10 cm: IoU = 5 / 15
    assert m["scene_iou_aabb"] == pytest.approx(1 / 3, abs=1e-9)
    assert m["scene_iou_obb"] == pytest.approx(1 / 3, abs=0.007)
    assert m["object_iou"] == pytest.approx(1 / 3, abs=0.01)
    assert m["trans_err_cm"] == pytest.approx(5.0, abs=0.05)
    assert m["rot_err_deg"] == pytest.approx(0.0, abs=1e-4)
    # the faces across the shift lie exactly 5 cm from the other cube (one in six: at the F@5cm threshold)
    assert m["fscore_5cm"] > 0.8 > 0.5 > m["fscore_1cm"]
    # cm^2: the four faces along the shift are half on the other cube and half 0-5 cm off it (25/6 cm^2), one
    # face across is 5 cm off (25), the other inside the other cube, min(y, 10-y, z, 10-z) from its faces (25/6)
    assert m["chamfer_l2"] == pytest.approx((4 * 25 / 6 + 25 + 25 / 6) / 6, rel=0.03)


def test_per_object_rows_are_what_the_means_are_made_of():
    gt = box_scene(2)
    moved = shifted(gt, [0.05, 0.0, 0.0])
    moved = moved.with_instances(moved.instances[:1])  # one box lost
    rows = []
    m = evaluate(gt, moved, objects=rows)
    assert [r["label"] for r in rows] == [i.label for i in gt.instances]
    found, lost = rows
    assert found["match"] == moved.instances[0].label and lost["match"] is None and "iou" not in lost
    assert found["iou"] == pytest.approx(1 / 3, abs=0.01) and m["object_iou"] == pytest.approx(found["iou"] / 2)
    assert found["chamfer_l2"] == pytest.approx(m["chamfer_l2"])  # the only matched pair
    assert found["fscore_1cm"] == pytest.approx(2 * m["fscore_1cm"])
    assert found["motion"] == "rigid" and found["trans_err_cm"] == pytest.approx(m["trans_err_cm"])


def test_scale_of_1_3():
    gt = box_scene(3)
    m = evaluate(gt, scaled(gt, 1.3))
    # each true cube sits inside its 1.3x prediction: IoU = 1 / 1.3^3
    assert m["scene_iou_aabb"] == pytest.approx(1 / 1.3**3, abs=1e-9)
    assert m["scene_iou_obb"] == pytest.approx(1 / 1.3**3, abs=0.007)
    assert m["object_iou"] == pytest.approx(1 / 1.3**3, abs=0.01)
    assert m["trans_err_cm"] == pytest.approx(0.0, abs=0.05)  # same centres


def test_missing_object():
    gt = box_scene(3)
    pred = gt.with_instances(gt.instances[:2])
    m = evaluate(gt, pred)
    assert m["object_iou"] == pytest.approx(2 / 3, abs=1e-9)
    assert m["scene_iou_aabb"] == pytest.approx(2 / 3, abs=1e-9)
    assert m["count_err"] == 1.0
    assert m["motion_acc"] == pytest.approx(2 / 3)
    assert m["fscore_1cm"] == pytest.approx(2 / 3)


def test_extra_object_counts_zero():
    gt = box_scene(2)
    extra = Instance("cube_9", "static", _box_mesh([0.1, 0.1, 0.1]),
                     np.repeat(make_pose(t=[0.0, 0.5, 0.05])[None], T_FRAMES, axis=0))
    m = evaluate(gt, gt.with_instances([*gt.instances, extra]))
    assert m["object_iou"] == pytest.approx(2 / 3, abs=1e-9)
    assert m["motion_acc"] == 1.0 and m["count_err"] == 1.0


def test_global_rigid_transform_changes_no_score():
    gt = toy_scene(n_frames=5, motion="rigid", n_objects=3, seed=1)
    pred = shifted(scaled(gt, 1.1), [0.02, -0.01, 0.0])
    rng = np.random.default_rng(7)
    T = make_pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 1.0, 3))
    base = evaluate(gt, pred)
    # the reconstruction picks another world, and so does the ground truth: no score changes
    for other_gt, other_pred in ((gt, moved(pred, T)), (moved(gt, T), pred), (moved(gt, T), moved(pred, T))):
        m = evaluate(other_gt, other_pred)
        for key, value in base.items():
            if math.isnan(value):
                assert math.isnan(m[key]), key
            else:
                assert m[key] == pytest.approx(value, rel=1e-3, abs=2e-3), key


def test_prediction_order_does_not_matter():
    gt = box_scene(3)
    pred = shifted(gt, [0.02, 0.0, 0.0])
    flipped = pred.with_instances(pred.instances[::-1])
    a, b = evaluate(gt, pred), evaluate(gt, flipped)
    assert a == pytest.approx(b, rel=1e-9, abs=1e-9, nan_ok=True)


def test_rotation_error_since_frame_0():
    gt = box_scene(1)
    R = make_pose(Rotation.from_euler("z", 10, degrees=True).as_matrix())
    poses = gt.instances[0].poses.copy()
    poses[1:] = poses[1:] @ R  # turned 10 deg about its centre from frame 1 on
    pred = gt.with_instances([dataclasses.replace(gt.instances[0], poses=poses)])
    m = evaluate(gt, pred)
    assert m["rot_err_deg"] == pytest.approx(10.0, abs=1e-6)  # median over frames: most frames are 10 deg off
    assert m["trans_err_cm"] == pytest.approx(0.0, abs=0.05)
    poses[1:-1] = gt.instances[0].poses[1:-1]  # only the last frame off: the median ignores it
    m = evaluate(gt, gt.with_instances([dataclasses.replace(gt.instances[0], poses=poses)]))
    assert m["rot_err_deg"] == pytest.approx(0.0, abs=1e-4)  # arccos near 1 resolves only ~1e-6 deg


def test_rotationally_symmetric_objects_are_left_out_of_rotation_error():
    import trimesh

    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    box = trimesh.creation.box([0.05, 0.1, 0.2])
    assert symmetry_axis(cyl.vertices, cyl.faces) is not None
    assert abs(symmetry_axis(cyl.vertices, cyl.faces) @ [0, 0, 1]) == pytest.approx(1.0, abs=1e-3)
    assert symmetry_axis(box.vertices, box.faces) is None
    # a spinning can: a reconstruction cannot see the spin, its rotation error is not scored
    spin = np.stack([make_pose(Rotation.from_euler("z", 10 * t, degrees=True).as_matrix(), [0, 0, 0.05])
                     for t in range(T_FRAMES)])
    can = Instance("can_0", "rigid", Mesh(cyl.vertices, cyl.faces), spin)
    gt = Scene((can,), _camera(T_FRAMES))
    still = dataclasses.replace(can, poses=np.repeat(spin[:1], T_FRAMES, axis=0))
    assert math.isnan(evaluate(gt, gt.with_instances([still]))["rot_err_deg"])
    # declared not symmetric in the ground truth's metadata: scored, 10 deg per frame (under the
    # 32-gon's quarter turn, its nearest discrete symmetry)
    declared = evaluate(gt.with_meta(symmetric=[]), gt.with_instances([still]))
    assert declared["rot_err_deg"] == pytest.approx(np.mean(10.0 * np.arange(T_FRAMES)), abs=1e-6)


def test_discrete_symmetries_of_boxes_and_an_l_bracket():
    import trimesh

    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()  # not aligned with the axes
    counts = {}
    for name, extents in (("box", [0.05, 0.1, 0.2]), ("square", [0.06, 0.06, 0.2]), ("cube", [0.1, 0.1, 0.1])):
        mesh = trimesh.creation.box(extents)
        counts[name] = len(symmetry_rotations(mesh.vertices @ R.T + 0.3, mesh.faces))
    bracket = trimesh.util.concatenate([trimesh.creation.box([0.1, 0.03, 0.005]),
                                        trimesh.creation.box([0.005, 0.03, 0.06], transform=make_pose(t=[0.05, 0, 0.03]))])
    bracket = trimesh.boolean.union([bracket.split()[0], bracket.split()[1]], engine="manifold")
    counts["bracket"] = len(symmetry_rotations(bracket.vertices, bracket.faces))
    assert counts == {"box": 4, "square": 8, "cube": 24, "bracket": 1}
    S = symmetry_rotations(*(lambda m: (m.vertices, m.faces))(trimesh.creation.box([0.05, 0.1, 0.2])))
    assert np.allclose(S[0], np.eye(3))
    assert all(abs(np.linalg.det(r) - 1.0) < 1e-9 for r in S)


def test_a_box_turned_by_a_half_turn_it_does_not_show_is_not_wrong():
    import trimesh

    box = trimesh.creation.box([0.06, 0.1, 0.04])
    poses = np.repeat(make_pose(t=[0.0, 0.0, 0.02])[None], T_FRAMES, axis=0)
    poses[:, 0, 3] = np.linspace(0.0, 0.05, T_FRAMES)
    inst = Instance("box_0", "rigid", Mesh(box.vertices, box.faces), poses)
    gt = Scene((inst,), _camera(T_FRAMES))
    half = make_pose(Rotation.from_euler("z", 180, degrees=True).as_matrix())
    ten = make_pose(Rotation.from_euler("z", 10, degrees=True).as_matrix())
    for turn, expected in ((half, 0.0), (half @ ten, 10.0), (ten, 10.0)):
        flipped = poses.copy()
        flipped[1:] = poses[1:] @ turn  # the track flips (and turns) after frame 0
        m = evaluate(gt, gt.with_instances([dataclasses.replace(inst, poses=flipped)]))
        assert m["rot_err_deg"] == pytest.approx(expected, abs=1e-4)


def _breathing_box() -> Instance:
    mesh = _box_mesh([0.1, 0.1, 0.1])
    grow = 1.0 + 0.1 * np.arange(T_FRAMES) / (T_FRAMES - 1)  # up to 10 % larger along X
    vertices = np.repeat(mesh.vertices[None], T_FRAMES, axis=0)
    vertices[:, :, 0] *= grow[:, None]
    return Instance("sponge_0", "deformable", mesh, np.repeat(make_pose(t=[0, 0, 0.05])[None], T_FRAMES, 0), vertices)


def test_deformable_errors():
    soft = _breathing_box()
    gt = Scene((soft,), _camera(T_FRAMES))
    m = evaluate(gt, gt)
    assert m["vertex_err_cm"] == 0.0 and m["volume_change_err_pct"] == pytest.approx(0.0, abs=1e-9)
    lifted = dataclasses.replace(soft, vertices=soft.vertices + [0.0, 0.0, 0.01])
    m = evaluate(gt, gt.with_instances([lifted]))
    assert m["vertex_err_cm"] == pytest.approx(1.0, abs=1e-9)
    assert m["vertex_err_p90_cm"] == pytest.approx(1.0, abs=1e-9)
    # a rigid copy of frame 0 misses the growth: volume change error = mean growth (0 .. 10 %)
    rigid = Instance("sponge_0", "rigid", soft.mesh, soft.poses)
    m = evaluate(gt, gt.with_instances([rigid]))
    assert m["volume_change_err_pct"] == pytest.approx(5.0, abs=1e-6)
    assert m["motion_acc"] == 0.0
    assert m["vertex_err_cm"] > 0.0 and m["deform_chamfer_l2"] > 0.0


def test_photometric_loss_known_colour_error():
    gt = box_scene(2, moving=False)
    black = np.array([0, 0, 0, 255], np.uint8)
    dark = gt.with_instances(
        [dataclasses.replace(inst, mesh=_box_mesh([0.1, 0.1, 0.1], black)) for inst in gt.instances]
    )
    expected = 100.0 * float(np.mean((COLOUR[:3] / 255.0) ** 2))
    assert evaluate(gt, dark)["pl"] == pytest.approx(expected, rel=1e-6)


class _Frame:
    def __init__(self, color, mask):
        self.color, self.mask = color, mask


def test_photometric_loss_against_input_frames():
    from ovow.bench.photometric import render

    gt = box_scene(2, moving=False)
    frames = []
    for t in range(gt.n_frames):
        color, ids, _ = render(gt, t)
        frames.append(_Frame(np.round(color * 255).astype(np.uint8), ids))
    assert evaluate(gt, gt, video=frames)["pl"] == pytest.approx(0.0, abs=1e-3)
    # an empty reconstruction renders black over the true object masks
    empty = evaluate(gt, gt.with_instances([]), video=frames)
    assert empty["pl"] == pytest.approx(100.0 * float(np.mean((COLOUR[:3] / 255.0) ** 2)), rel=1e-3)
    assert empty["object_iou"] == 0.0 and empty["scene_iou_aabb"] == 0.0 and empty["count_err"] == 2.0


# --------------------------------------------------------------------------- parts


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_monte_carlo_box_iou_matches_the_exact_one(seed):
    rng = np.random.default_rng(seed)
    lo_a = rng.uniform(0, 1, (3, 3))
    a = np.stack([lo_a, lo_a + rng.uniform(0.1, 0.5, (3, 3))], axis=1)
    b = a + rng.normal(0, 0.1, (3, 1, 3))
    exact = aabb_union_iou(a, b)
    mc = box_union_iou([aabb_as_box(x) for x in a], [aabb_as_box(x) for x in b])
    assert mc == pytest.approx(exact, abs=0.01)


def test_box_iou_edge_cases():
    a = np.array([[[0, 0, 0], [1, 1, 1]]], float)
    assert aabb_union_iou(a, a + 2) == 0.0
    assert aabb_union_iou(a, np.zeros((0, 2, 3))) == 0.0
    assert box_union_iou([aabb_as_box(a[0])], [aabb_as_box(a[0] + 2)]) == 0.0
    R = gravity_frame(np.array([0.0, -1.0, 0.0]))  # camera looking horizontally, -Y up
    assert R @ [0.0, -1.0, 0.0] == pytest.approx([0, 0, 1])
    assert R @ [0.0, 0.0, 1.0] == pytest.approx([1, 0, 0])


def test_solid_iou_of_nested_and_disjoint_spheres():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    a = Solid.build(s.vertices, s.faces)
    b = Solid.build(s.vertices * 1.3, s.faces)
    eye = np.eye(4)
    assert solid_iou(a, eye, a, eye) == 1.0
    assert solid_iou(a, eye, b, eye) == pytest.approx(1 / 1.3**3, abs=0.01)
    assert solid_iou(a, eye, a, make_pose(t=[0.2, 0, 0])) == 0.0


def test_in_camera0_and_eval_frames():
    scene = toy_scene(n_frames=4, seed=2)
    c0 = in_camera0(scene)
    assert c0.camera.world_to_camera[0] == pytest.approx(np.eye(4), abs=1e-12)
    assert c0.world_vertices(0, 2) == pytest.approx(
        scene.world_vertices(0, 2) @ scene.camera.world_to_camera[0][:3, :3].T + scene.camera.world_to_camera[0][:3, 3]
    )
    assert eval_frames(108, 7).tolist() == [0, 18, 36, 54, 71, 89, 107]
    assert eval_frames(3, 7).tolist() == [0, 1, 2]


def test_mismatched_frame_counts_are_refused():
    with pytest.raises(BenchError, match="frames"):
        evaluate(box_scene(2, n_frames=5), box_scene(2, n_frames=4))


def test_config_is_honoured():
    gt = box_scene(2)
    far = shifted(gt, [0.5, 0.5, 0.0])  # no overlap: matched only within match_radius of the centroids
    assert evaluate(gt, far)["object_iou"] == 0.0 and math.isnan(evaluate(gt, far)["chamfer_l2"])
    loose = evaluate(gt, far, config=MetricsConfig(match_radius=1.0))
    assert loose["chamfer_l2"] > 100.0 and loose["motion_acc"] == 1.0
    with pytest.raises(BenchError, match="no objects"):
        evaluate(gt.with_instances([]), gt)


def test_the_seen_share_of_each_true_surface():
    # three 10 cm cubes on the ground, the camera in front of the middle one and above them all:
    # the middle cube shows its front and top (2 of 6 faces), the outer two also the side facing the camera
    gt = box_scene(3, moving=False)
    rows = []
    evaluate(gt, gt, objects=rows)
    assert [r["seen"] for r in rows] == pytest.approx([0.5, 1 / 3, 0.5], abs=0.02)
    # a 4 cm cube right behind the middle one: the camera sees none of it
    behind = Instance("small_3", "static", _box_mesh([0.04, 0.04, 0.04]), np.repeat(make_pose(t=[0.0, 0.08, 0.02])[None], T_FRAMES, axis=0))
    hidden = gt.with_instances(gt.instances + (behind,))
    rows = []
    evaluate(hidden, hidden, objects=rows)
    assert rows[-1]["seen"] == 0.0 and [r["seen"] for r in rows[:3]] == pytest.approx([0.5, 1 / 3, 0.5], abs=0.02)
