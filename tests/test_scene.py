"""The data model: construction-time validation, Scene.validate(), immutability, frame maths."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ovow.errors import SceneValidationError
from ovow.scene import Camera, Ground, Instance, Lighting, Mesh, Motion, invert_se3, make_pose
from ovow.synth.toy import toy_scene

# a closed tetrahedron with outward faces
TET_V = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def tet(**kw) -> Mesh:
    return Mesh(TET_V, TET_F, **kw)


def poses(T: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.repeat(np.eye(4)[None], T, axis=0)
    out[:, :3, :3] = Rotation.random(T, random_state=seed).as_matrix()
    out[:, :3, 3] = rng.normal(size=(T, 3))
    return out


def problems_of(fn) -> list[str]:
    with pytest.raises(SceneValidationError) as info:
        fn()
    return info.value.problems


# --------------------------------------------------------------------------- Mesh


def test_mesh_watertight_volume_and_colours():
    m = tet(vertex_colors=np.full((4, 3), 0.5))
    assert m.watertight and m.volume == pytest.approx(0.1**3 / 6)
    assert m.vertex_colors.dtype == np.uint8 and m.vertex_colors.shape == (4, 4)
    assert (m.vertex_colors[:, 3] == 255).all() and m.vertex_colors[0, 0] == 128
    assert not Mesh(TET_V, TET_F[:3]).watertight  # open
    assert not Mesh(TET_V, TET_F[[0, 0, 1, 2, 3]]).watertight  # a face twice
    flipped = TET_F.copy()
    flipped[0] = flipped[0, ::-1]
    assert not Mesh(TET_V, flipped).watertight  # inconsistent orientation
    np.testing.assert_array_equal(m.bounds, [[0, 0, 0], [0.1, 0.1, 0.1]])


def test_mesh_problems_name_the_field():
    got = problems_of(lambda: Mesh(TET_V[:, :2], TET_F))
    assert got == ["mesh.vertices must be (N, 3), got (4, 2)"]
    got = problems_of(lambda: Mesh(TET_V, TET_F + 1))
    assert "mesh.faces index vertices outside 0..3 (min 1, max 4)" in got
    bad = TET_V.copy()
    bad[1, 0] = np.nan
    assert any("mesh.vertices has 1 non-finite" in p for p in problems_of(lambda: Mesh(bad, TET_F)))
    got = problems_of(lambda: tet(uv=np.zeros((4, 2))))
    assert got == ["mesh: uv and texture go together; give both or neither"]
    got = problems_of(lambda: tet(uv=np.zeros((3, 2)), texture=np.zeros((4, 4, 3)), vertex_colors=np.zeros((5, 4))))
    assert "mesh.vertex_colors must be (4, 4), got (5, 4)" in got and "mesh.uv must be (4, 2), got (3, 2)" in got
    assert any("cannot be read as float64" in p for p in problems_of(lambda: Mesh([["a", "b", "c"]] * 4, TET_F)))


# --------------------------------------------------------------------------- Instance


def test_instance_reports_every_problem_at_once():
    bad = poses(3)
    bad[1, :3, :3] *= 1.1  # not orthonormal
    bad[2, 3, :] = [0, 0, 1, 1]  # last row
    got = problems_of(lambda: Instance("../evil", "rigid", tet(), bad, density=-1.0, friction=float("nan")))
    text = "\n".join(got)
    assert "not safe as a file name" in text
    assert "instance '../evil'.poses: rotation block not orthonormal with det +1 at frame(s) [1]" in text
    assert "instance '../evil'.poses: last row must be [0, 0, 0, 1]" in text
    assert "instance '../evil'.density must be finite and > 0, got -1.0" in text
    assert "instance '../evil'.friction must be finite" in text
    assert len(got) == 5


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"poses": np.zeros((3, 3, 4))}, "instance 'mug_0'.poses must be (N, 4, 4), got (3, 3, 4)"),
        ({"poses": np.zeros((0, 4, 4))}, "instance 'mug_0'.poses has no frames"),
        ({"poses": np.full((2, 4, 4), np.inf)}, "instance 'mug_0'.poses has 32 non-finite value(s)"),
        ({"poses": np.diag([1.0, 1, -1, 1])[None]}, "rotation block not orthonormal with det +1 at frame(s) [0]"),
        ({"motion": "wobbly"}, "instance 'mug_0'.motion must be one of static/rigid/deformable"),
        ({"motion": "static"}, "a static instance has one pose for all frames"),
        ({"motion": "deformable"}, "instance 'mug_0'.vertices (T, V, 3) is required for a deformable instance"),
        ({"motion": "deformable", "vertices": np.zeros((2, 4, 3))}, "instance 'mug_0'.vertices must be (3, 4, 3)"),
        ({"vertices": np.zeros((3, 4, 3))}, "instance 'mug_0'.vertices is only for deformable instances"),
        ({"mass": 0.0}, "instance 'mug_0'.mass must be finite and > 0"),
        ({"density": "heavy"}, "instance 'mug_0'.density must be a number"),
        ({"mesh": "mesh.ply"}, "instance 'mug_0'.mesh must be an ovow.Mesh, got str"),
        ({"label": ""}, "label is empty"),
        ({"label": "a" * 201}, "is 201 characters; at most 200"),
        ({"label": "a\\b"}, "not safe as a file name"),
        ({"label": ".hidden"}, "not safe as a file name"),
        ({"label": "tab\there"}, "not safe as a file name"),
        ({"label": 3}, "label must be a string, got int"),
    ],
)
def test_instance_field_errors(change, message):
    kw = {"label": "mug_0", "motion": "rigid", "mesh": tet(), "poses": poses(3)} | change
    got = problems_of(lambda: Instance(**kw))
    assert any(message in p for p in got), got


def test_instance_accepts_float32_rotations_and_is_immutable():
    p = poses(4).astype(np.float32)  # rotation error ~1e-7, within ROTATION_TOL
    inst = Instance("box_0", Motion.RIGID, tet(), p, mass=2.0)
    assert inst.poses.dtype == np.float64 and not inst.poses.flags.writeable
    assert inst.effective_mass() == 2.0 and inst.motion is Motion.RIGID and str(inst.motion) == "rigid"
    with pytest.raises(ValueError):
        inst.poses[0, 0, 0] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        inst.label = "other"
    src = poses(2)
    inst2 = Instance("box_1", "rigid", tet(), src)
    src[0, 0, 3] = 99.0  # the instance holds a copy
    assert inst2.poses[0, 0, 3] != 99.0
    assert Instance("box_2", "static", tet(), np.eye(4)[None]).effective_mass() == pytest.approx(500 * 0.1**3 / 6)


def test_deformable_world_vertices_follow_eq_11():
    T = 3
    verts = TET_V[None] * np.array([1.0, 1.5, 2.0])[:, None, None]
    p = poses(T, seed=4)
    inst = Instance("cloth_0", "deformable", tet(), p, vertices=verts)
    for t in range(T):
        np.testing.assert_allclose(inst.world_vertices(t), verts[t] @ p[t, :3, :3].T + p[t, :3, 3])
    np.testing.assert_array_equal(inst.local_vertices(1), verts[1])


# --------------------------------------------------------------------------- Camera, Ground, Lighting


def test_camera_ground_lighting_checks():
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    cam = Camera.static(K, 4, 64, 48)
    assert cam.n_frames == 4 and cam.K.shape == (4, 3, 3)
    got = problems_of(lambda: Camera(np.stack([K] * 3), np.stack([np.eye(4)] * 2), 64, 48))
    assert "camera.K has 3 frames but world_to_camera has 2" in got
    bad_K = K.copy()
    bad_K[0, 0] = 0
    assert "camera.K: focal lengths fx, fy must be > 0" in problems_of(lambda: Camera.static(bad_K, 1, 64, 48))
    got = problems_of(lambda: Camera.static(K, 1, 0, True))
    assert "camera.width must be a positive integer, got 0" in got and "camera.height must be a positive integer, got True" in got
    got = problems_of(lambda: Camera(np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), 64, 48))
    assert got == ["camera.world_to_camera has no frames; a scene needs at least one"]
    assert "ground.normal must be a non-zero vector" in problems_of(lambda: Ground([0, 0, 0]))
    np.testing.assert_allclose(Ground([0, 0, 2.0], 0.5).normal, [0, 0, 1])
    assert Ground().is_aligned and not Ground([0, 1, 1], 0).is_aligned
    assert "ground.offset must be finite" in problems_of(lambda: Ground([0, 0, 1], np.nan))
    got = problems_of(lambda: Lighting(environment=np.zeros((4, 8)), ambient=[1, 2]))
    assert "lighting.environment must be (N, N, 3), got (4, 8)" in got and "lighting.ambient must be (3,), got (2,)" in got


def test_camera_projection_matches_convention():
    # a camera at the origin looking along +Z (OpenCV): the point (0, 0, 2) lands on the principal point
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    E = make_pose(Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix(), [0.1, 0.2, 0.3])
    cam = Camera.static(K, 2, 64, 48, world_to_camera=E)
    point_cam = np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0]])
    world = (invert_se3(E) @ np.c_[point_cam, np.ones(2)].T).T[:, :3]
    uv, z = cam.project(world, 1)
    np.testing.assert_allclose(uv, [[32, 24], [52, 14]], atol=1e-9)
    np.testing.assert_allclose(z, [2.0, 1.0])
    np.testing.assert_allclose(cam.centers[0], invert_se3(E)[:3, 3])


def test_invert_se3_is_exact():
    T = poses(20, seed=3)
    np.testing.assert_allclose(invert_se3(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(invert_se3(T), np.linalg.inv(T), atol=1e-12)


# --------------------------------------------------------------------------- Scene


def test_scene_checks_labels_frames_fps_meta():
    scene = toy_scene(4, "rigid", n_objects=2)
    a, b = scene.instances
    got = problems_of(lambda: scene.with_instances([a, dataclasses.replace(b, label=a.label)]))
    assert f"instance {a.label!r}: label used twice; labels must be unique" in got
    short = dataclasses.replace(b, poses=b.poses[:3])
    assert f"instance {b.label!r}.poses has 3 frames, the camera has 4" in problems_of(lambda: scene.with_instances([a, short]))
    assert "scene.fps must be > 0, got 0" in problems_of(lambda: scene.replace(fps=0))
    assert any("meta values must be JSON-like" in p for p in problems_of(lambda: scene.replace(meta={"x": object()})))
    assert "scene.instances[1] must be an ovow.Instance, got str" in problems_of(lambda: scene.with_instances([a, "b"]))


def test_validate_returns_every_problem_naming_instance_and_field():
    good = toy_scene(2, "static", n_objects=1)
    assert good.validate() == []
    p = np.repeat(np.eye(4)[None], 2, axis=0)
    open_mesh = Instance("open_0", "static", Mesh(TET_V, TET_F[:3]), p)
    inverted = Instance("inside_out_1", "static", Mesh(TET_V, TET_F[:, ::-1]), p)
    flat_v = TET_V.copy()
    flat_v[3] = [0.05, 0.05, 0.0]
    flat = Instance("flat_2", "static", Mesh(flat_v, TET_F), p)
    scene = good.with_instances([*good.instances, open_mesh, inverted, flat])
    got = scene.validate()
    assert "instance 'open_0'.mesh is not watertight (open or non-manifold edges)" in got
    assert any(m.startswith("instance 'inside_out_1'.mesh has volume -1.667e-04 m^3") for m in got)
    assert any(m.startswith("instance 'flat_2'.mesh is flat (0.00 mm thick)") for m in got)
    assert not any(good.instances[0].label in m for m in got)


def test_scene_frame_bounds_and_replace():
    scene = toy_scene(5, "rigid", n_objects=3, seed=2)
    assert scene.n_frames == 5 and scene.labels == ["box_0", "cylinder_1", "sphere_2"]
    one = scene.frame(-1)
    assert one.n_frames == 1 and one.meta["source_frame"] == 4
    np.testing.assert_array_equal(one.instance("box_0").poses[0], scene.instance(0).poses[4])
    with pytest.raises(IndexError):
        scene.frame(5)
    with pytest.raises(KeyError, match="no instance labelled 'mug_9'"):
        scene.instance("mug_9")
    lo, hi = scene.bounds()
    assert lo[2] == pytest.approx(0.0, abs=1e-12) and scene.diagonal == pytest.approx(np.linalg.norm(hi - lo))
    tagged = scene.with_meta(stage="test")
    assert tagged.meta["stage"] == "test" and "stage" not in scene.meta
    with pytest.raises(TypeError):
        tagged.meta["stage"] = "x"  # frozen metadata
