"""Objects whose reconstructed bottom cannot hold them get a foot; supports are not overestimated."""

from __future__ import annotations

import numpy as np
import trimesh

from ovow import Instance, Mesh
from ovow.physics.assemble import assemble
from ovow.physics.contact import Body, LocalCloud, support_gap
from ovow.physics.foot import foot_height
from ovow.physics.verify import verify
from ovow.scene import make_pose
from ovow.synth.toy import toy_scene

HULL = {"collision": "hull", "cache_dir": False}


def _can_on_a_lump(motion="static", n_frames=3):
    """A can whose bottom was filled down to 3 cm above the ground, with a stray lump under its rim reaching it."""
    body = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)
    body.apply_translation([0.0, 0.0, 0.03 + 0.045])
    lump = trimesh.creation.cylinder(radius=0.008, height=0.035, sections=16)
    lump.apply_translation([0.033, 0.0, 0.0175 + 0.001])  # overlaps the body by 3.5 mm (one solid)
    can = trimesh.boolean.union([body, lump], engine="manifold")
    assert can.is_watertight
    pose = make_pose(t=[0.0, 0.0, 0.0])
    return Instance("can_0", motion, Mesh(can.vertices, can.faces), pose[None].repeat(n_frames, 0))


def _scene(*instances):
    return toy_scene(n_frames=len(instances[0].poses), n_objects=1, seed=0).with_instances(list(instances))


def test_foot_height_is_the_lowest_cross_section_holding_the_centre_of_mass():
    can = _can_on_a_lump()
    world = can.world_vertices(0)
    com = np.array([0.0, 0.0, 0.075])
    assert abs(foot_height(world, com, 0.002, 0.001) - 0.029) < 1e-3  # the lump ends 1 mm lower
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    flat = np.asarray(box.vertices) + [0.0, 0.0, 0.05]
    assert foot_height(flat, np.array([0.0, 0.0, 0.05]), 0.002, 0.001) == 0.0
    # a centre of mass outside the whole object (an overhang) cannot be held by any foot
    assert foot_height(flat, np.array([0.2, 0.0, 0.05]), 0.002, 0.001) == np.inf


def test_an_object_resting_on_a_lump_stands_on_its_foot():
    scene = _scene(_can_on_a_lump())
    before = assemble(scene, ground="scene", foot_max=0.0)
    after = assemble(scene, ground="scene")
    assert not verify(before, **HULL).stable  # on the lump it tips over
    assert set(after.meta["assembly"]["feet_m"]) == {"can_0"}
    mesh = after.instances[0].mesh
    assert mesh.watertight and mesh.volume > before.instances[0].mesh.volume
    assert np.ptp(mesh.vertices[:, 2]) < np.ptp(before.instances[0].mesh.vertices[:, 2]) + 1e-6  # only filled below
    report = verify(after, **HULL)
    assert report.stable and report.valid, report.table()


def test_a_foot_taller_than_allowed_is_not_added():
    scene = _scene(_can_on_a_lump())
    out = assemble(scene, ground="scene", foot_max=0.2)  # the can needs 0.03 m of its 0.12 m: 25 %
    assert out.meta["assembly"]["feet_m"] == {"can_0": "too tall"}
    np.testing.assert_array_equal(out.instances[0].mesh.vertices, scene.instances[0].mesh.vertices)


def test_support_height_is_not_raised_by_a_steep_facet_nearby():
    # a flat top at z = 0 sampled 2 cm apart, with one bevelled point 1 cm from the query
    points = np.array([[0.0, 0.02, 0.0], [0.0, -0.02, 0.0], [0.01, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    body = Body("board", LocalCloud(points, normals, 0.025), np.eye(3), np.zeros(3), False, np.inf)
    bottom = np.array([[0.0, 0.0, 0.01], [0.0, 0.005, 0.01], [0.0, -0.005, 0.01]])
    # the bevel's tangent plane rises 7.5 mm at the query: measured from it the object would float
    assert abs(support_gap(bottom, body, 0.03, 0.5) - 0.01) < 1e-9


def test_a_knife_edge_support_gets_a_foot_unless_no_tilt_is_asked_for():
    # a box balanced on a ridge 8 mm wide under its middle: the centre of mass is inside its contact, by 4 mm
    box = trimesh.creation.box((0.06, 0.1, 0.08))
    box.apply_translation([0.0, 0.0, 0.01 + 0.04])
    ridge = trimesh.creation.box((0.06, 0.008, 0.011))
    ridge.apply_translation([0.0, 0.0, 0.0055])
    rocker = trimesh.boolean.union([box, ridge], engine="manifold")
    inst = Instance("box_0", "static", Mesh(rocker.vertices, rocker.faces), make_pose()[None].repeat(2, 0))
    scene = _scene(inst)
    feet = assemble(scene, ground="scene").meta["assembly"]["feet_m"]
    assert abs(feet["box_0"] - 0.01) < 1e-3  # filled up to the box's own bottom
    assert assemble(scene, ground="scene", foot_tilt_deg=0.0).meta["assembly"]["feet_m"] == {}


def _lying_dumbbell():
    """Two 3 cm discs on a 12 cm bar lying along X on the ground: it rests on the two discs' rims."""
    parts = []
    turn = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # cylinder axis Z -> X
    for x in (-0.06, 0.06):
        disc = trimesh.creation.cylinder(radius=0.03, height=0.02, sections=48)
        disc.apply_transform(make_pose(R=turn, t=[x, 0.0, 0.03]))
        parts.append(disc)
    bar = trimesh.creation.cylinder(radius=0.008, height=0.12, sections=24)
    bar.apply_transform(make_pose(R=turn, t=[0.0, 0.0, 0.03]))
    parts.append(bar)
    dumbbell = trimesh.boolean.union(parts, engine="manifold")
    return Instance("dumbbell_0", "static", Mesh(dumbbell.vertices, dumbbell.faces), make_pose()[None].repeat(2, 0))


def test_a_dumbbell_on_its_rims_gets_a_pad_under_each_disc_and_nothing_under_its_bar():
    scene = _scene(_lying_dumbbell())
    out = assemble(scene, ground="scene")
    assert set(out.meta["assembly"]["feet_m"]) == {"dumbbell_0"}  # two rims: a knife edge
    inst = out.instances[0]
    surface = trimesh.Trimesh(inst.world_vertices(0), inst.mesh.faces).sample(20_000, seed=0)
    # one hull under both discs laid a plate from disc to disc, 2 cm under the bar
    assert not ((np.abs(surface[:, 0]) < 0.045) & (surface[:, 2] < 0.015)).any()
    assert out.instances[0].mesh.volume < scene.instances[0].mesh.volume * 1.02
    report = verify(out, **HULL)
    assert report.stable and report.valid, report.table()
