"""Objects tilted a little on the ground are laid flat before contact projection (stable in verify)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ovow import Instance, Mesh
from ovow.physics.assemble import assemble
from ovow.physics.config import AssemblyConfig
from ovow.physics.contact import level_on_ground, level_rotation, resting_faces, resting_normals
from ovow.physics.verify import verify
from ovow.scene import make_pose
from ovow.synth.toy import toy_scene

HULL = {"collision": "hull", "cache_dir": False}
HOLD = AssemblyConfig().level_hold_deg


def _tilted_box(label, deg, x=0.0, motion="rigid", n_frames=4, size=(0.06, 0.04, 0.16)):
    m = trimesh.creation.box(size)
    R = Rotation.from_euler("y", deg, degrees=True).as_matrix()
    lowest = -(np.asarray(m.vertices) @ R.T)[:, 2].min()
    pose = make_pose(R=R, t=[x, 0.0, lowest])
    return Instance(label, motion, Mesh(m.vertices, m.faces), pose[None].repeat(n_frames, 0))


def _scene(*instances):
    return toy_scene(n_frames=len(instances[0].poses), n_objects=1, seed=0).with_instances(list(instances))


def test_resting_faces_of_a_box_are_its_six_sides():
    m = trimesh.creation.box((0.1, 0.2, 0.3))
    normals = resting_normals(Mesh(m.vertices, m.faces), np.zeros(3))
    assert len(np.unique(np.round(normals, 6), axis=0)) == 6
    # a centre of mass beyond the top face projects outside every side: only the top and bottom hold it
    normals = resting_normals(Mesh(m.vertices, m.faces), np.array([0.0, 0.0, 0.2]))
    np.testing.assert_allclose(np.sort(normals[:, 2]), [-1, 1], atol=1e-12)
    # a tessellated sphere has no face to stand on
    ball = trimesh.creation.icosphere(3, 0.05)
    assert len(resting_normals(Mesh(ball.vertices, ball.faces), np.zeros(3), 0.02)) == 0


def test_level_rotation_turns_the_nearest_face_flat_or_nothing():
    normals = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R = Rotation.from_euler("x", 8, degrees=True).as_matrix()
    Q = level_rotation(R, normals, 15.0)
    np.testing.assert_allclose(Q @ R @ normals[0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(level_rotation(R, normals, 5.0), np.eye(3))  # leaning more than allowed
    np.testing.assert_allclose(level_rotation(np.eye(3), normals, 15.0), np.eye(3))
    np.testing.assert_allclose(level_rotation(R, normals, 15.0, min_tilt_deg=10.0), np.eye(3))  # flat enough


def test_tilted_objects_on_the_ground_are_levelled_and_lifted_ones_kept():
    tilted = _tilted_box("box_0", 7.0)
    leaning = _tilted_box("box_1", 25.0, x=0.3)
    lifted = _tilted_box("box_2", 7.0, x=-0.3)
    lifted = Instance("box_2", "rigid", lifted.mesh, lifted.poses + np.pad(np.full((4, 1, 1), 0.2), ((0, 0), (2, 1), (3, 0))))
    out, turned = level_on_ground(_scene(tilted, leaning, lifted), 15.0, 0.02, 0.02)
    assert set(turned) == {"box_0"} and turned["box_0"] == pytest.approx(7.0, abs=1e-6)
    R = out.instances[0].poses[:, :3, :3]
    np.testing.assert_allclose(R[:, 2, 2], 1.0, atol=1e-12)  # upright
    # turned about the centre of mass: it stays where it was
    np.testing.assert_allclose(out.instances[0].poses[:, :3, 3], tilted.poses[:, :3, 3], atol=1e-12)
    for k in (1, 2):
        np.testing.assert_allclose(out.instances[k].poses, [leaning, lifted][k - 1].poses)


def test_a_slightly_tilted_tall_box_stands_after_assembly():
    scene = _scene(_tilted_box("box_0", 12.0, motion="static"))
    before = verify(assemble(scene, ground="scene", level_tilt_deg=0.0, foot_max=0.0), **HULL)
    after = verify(assemble(scene, ground="scene"), **HULL)
    assert not before.stable  # left on one edge, it falls onto its face
    assert after.stable and after.valid, after.table()


def _dumbbell(sections: int = 96) -> Mesh:
    """Two discs (radius 3.5 cm) on a bar along x, centre of mass at the origin."""
    parts = [trimesh.creation.cylinder(radius=0.035, height=0.02, sections=sections,
                                       transform=make_pose(R=Rotation.from_euler("y", 90, degrees=True).as_matrix(),
                                                           t=[x, 0.0, 0.0])) for x in (-0.05, 0.05)]
    parts.append(trimesh.creation.cylinder(radius=0.01, height=0.1, sections=sections,
                                           transform=make_pose(R=Rotation.from_euler("y", 90, degrees=True).as_matrix())))
    m = trimesh.util.concatenate(parts)
    return Mesh(m.vertices, m.faces)


def test_the_strips_between_a_dumbbells_rims_are_no_faces_to_rest_on():
    # lying, a dumbbell rests on its two rims; the hull's strips between them hold its centre of mass by
    # 1.1 mm at 35 mm (1.9 deg), a knife edge a simulator's collision hulls do not have: only its ends count
    normals, firm = resting_faces(_dumbbell(), np.zeros(3), 0.005, HOLD)
    assert len(normals) == 2 + 96
    np.testing.assert_allclose(np.sort(normals[firm][:, 0]), [-1.0, 1.0], atol=1e-9)
    # a box's faces all hold
    box = trimesh.creation.box((0.06, 0.04, 0.16))
    assert resting_faces(Mesh(box.vertices, box.faces), np.zeros(3), 0.005, HOLD)[1].all()


def test_a_dumbbell_lying_on_one_rim_is_not_turned_onto_a_strip():
    # left as it is, contact projection puts its lower rim on the ground and the foot (ovow.physics.foot) under it
    mesh = _dumbbell()
    R = Rotation.from_euler("y", 4.0, degrees=True).as_matrix()  # one disc 7 mm lower than the other
    pose = make_pose(R=R, t=[0.0, 0.0, -(np.asarray(mesh.vertices) @ R.T)[:, 2].min()])
    scene = _scene(Instance("dumbbell_0", "rigid", mesh, pose[None].repeat(4, 0)))
    _, turned = level_on_ground(scene, 15.0, 0.02, 0.005)
    assert turned  # without the hold margin it is laid on the strip under it, which CoACD's hulls do not have
    out, turned = level_on_ground(scene, 15.0, 0.02, 0.005, hold_tilt_deg=HOLD)
    assert not turned
    np.testing.assert_allclose(out.instances[0].poses, scene.instances[0].poses)
