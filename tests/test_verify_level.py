"""Objects tilted a little on the ground are laid flat before contact projection (stable in verify)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ovow import Instance, Mesh
from ovow.physics.assemble import assemble
from ovow.physics.contact import level_on_ground, level_rotation, resting_normals
from ovow.physics.verify import verify
from ovow.scene import make_pose
from ovow.synth.toy import toy_scene

HULL = {"collision": "hull", "cache_dir": False}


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
