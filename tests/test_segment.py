"""Scene decomposition: given masks, geometric segmentation, stacking, tracking, labels."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh

from ovow.io.sequence import ArraySequence
from ovow.recon.camera import track_camera
from ovow.recon.geometry import render_rgbd
from ovow.recon.labels import colour_name, describe, shape_noun
from ovow.recon.segment import SegmentConfig, decompose, segment
from ovow.scene import Camera, Mesh, make_pose
from ovow.synth.toy import look_at

SIZE = 128
LABEL = re.compile(r"^[a-z]+_[a-z]+_\d+$")


def _box(extents) -> Mesh:
    m = trimesh.creation.box(extents)
    return Mesh(m.vertices, m.faces)


def _film(objects: list[tuple[Mesh, np.ndarray]], colors, n_frames: int = 1, size: int = SIZE):
    """Meshes with (T, 4, 4) poses on a slab (z = 0), filmed from a fixed elevated camera."""
    slab = _box([1.6, 1.6, 0.02])
    meshes = [m for m, _ in objects] + [slab]
    poses = np.stack([p for _, p in objects] + [np.repeat(make_pose(t=[0, 0, -0.01])[None], n_frames, 0)])
    f = 1.2 * size
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    camera = Camera.static(K, n_frames, size, size, world_to_camera=look_at([0.0, -0.55, 0.55], [0.0, 0.0, 0.05]))
    colors = np.concatenate([np.asarray(colors, np.uint8), [[150, 140, 120]]])
    seq = render_rgbd(meshes, poses, camera, colors=colors)
    return seq, camera


def _still(pose, T=1):
    return np.repeat(np.asarray(pose, np.float64)[None], T, 0)


def _without_masks(seq) -> ArraySequence:
    return ArraySequence(np.array([f.color for f in seq]), np.array([f.depth for f in seq]), K=seq.K)


def _can(centre):
    """A 6 cm x 10 cm can standing still with its centre at ``centre``."""
    return Mesh.from_trimesh(trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48)), _still(make_pose(t=centre))


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _spread(T=1):
    return [
        (_box([0.08, 0.06, 0.1]), _still(make_pose(t=[-0.15, 0.0, 0.05]), T)),
        (Mesh.from_trimesh(trimesh.creation.cylinder(radius=0.04, height=0.12, sections=48)),
         _still(make_pose(t=[0.0, 0.1, 0.06]), T)),
        (Mesh.from_trimesh(trimesh.creation.icosphere(3, radius=0.05)), _still(make_pose(t=[0.15, -0.02, 0.05]), T)),
    ]


def test_objects_found_without_masks():
    seq, camera = _film(_spread(), [[200, 30, 30], [30, 180, 30], [30, 30, 200]])
    dec = decompose(_without_masks(seq), camera)
    assert dec.support is not None and not dec.given_masks
    # the support is the slab top, z = 0 in the toy world (the camera given holds that world)
    assert dec.support.normal[2] > 0.99 and abs(dec.support.offset) < 0.005
    assert len(dec.tracks) == 3
    truth = seq[0].mask
    for tr in dec.tracks:
        assert LABEL.match(tr.label), tr.label
        best = max(_iou(tr.masks[0], truth == i) for i in (1, 2, 3))
        assert best > 0.8
    assert len({tr.label for tr in dec.tracks}) == 3
    colours = sorted(tr.label.split("_")[0] for tr in dec.tracks)
    assert colours == ["blue", "green", "red"]


def test_stacked_objects_are_separate_instances():
    lower = (_box([0.14, 0.14, 0.06]), _still(make_pose(t=[0.0, 0.0, 0.03])))
    upper = (_box([0.07, 0.07, 0.07]), _still(make_pose(t=[0.0, 0.0, 0.095])))
    seq, camera = _film([lower, upper], [[200, 200, 40], [40, 40, 200]])
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 2
    truth = seq[0].mask
    for i in (1, 2):
        assert max(_iou(tr.masks[0], truth == i) for tr in tracks) > 0.8


def test_moving_object_keeps_one_instance():
    T = 5
    poses = np.stack([make_pose(t=[-0.1 + 0.05 * t, 0.0, 0.04]) for t in range(T)])
    still = _still(make_pose(t=[0.0, 0.15, 0.05]), T)
    seq, camera = _film([(_box([0.08, 0.08, 0.08]), poses), (_box([0.06, 0.06, 0.1]), still)],
                        [[200, 40, 40], [40, 200, 40]], n_frames=T)
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 2
    truth = np.array([f.mask for f in seq])
    for tr in tracks:
        assert (tr.areas > 0).all()  # seen, and associated, in every frame
        ious = [max(_iou(tr.masks[t], truth[t] == i) for i in (1, 2)) for t in range(T)]
        assert min(ious) > 0.75


def test_given_masks_are_used_and_small_ones_dropped():
    seq, camera = _film(_spread(), [[200, 30, 30], [30, 180, 30], [30, 30, 200]])
    masks = np.array([f.mask for f in seq])
    masks[masks == 4] = 0  # the slab is background
    masks[0, :3, :3] = 9  # a 9-pixel instance: under tau_area
    given = ArraySequence(np.array([f.color for f in seq]), np.array([f.depth for f in seq]), K=seq.K, masks=masks)
    dec = decompose(given, camera)
    assert dec.given_masks and len(dec.tracks) == 3
    assert any("9" in d and "tau_area" in d for d in dec.dropped)
    for tr, i in zip(dec.tracks, (1, 2, 3)):
        assert np.array_equal(tr.masks[0], masks[0] == i)
    assert dec.support is not None


def test_given_masks_without_a_visible_support_are_named_with_the_camera_up():
    seq, camera = _film(_spread(), [[200, 30, 30], [30, 180, 30], [30, 30, 200]])
    masks = np.array([f.mask for f in seq])
    depth = np.array([f.depth for f in seq])
    depth[masks == 4] = 0.0  # the slab is not seen: no support plane, the boxes float before nothing
    masks[masks == 4] = 0
    given = ArraySequence(np.array([f.color for f in seq]), depth, K=seq.K, masks=masks)
    dec = decompose(given, camera)
    assert dec.support is None and dec.given_masks
    assert len(dec.tracks) == 3 and all(LABEL.match(tr.label) for tr in dec.tracks)


def test_tau_area_is_configurable():
    seq, camera = _film(_spread(), [[200, 30, 30], [30, 180, 30], [30, 30, 200]])
    tracks = segment(_without_masks(seq), camera, SegmentConfig(tau_area=10**6))
    assert tracks == []


def test_empty_table_gives_no_instances():
    seq, camera = _film([], np.zeros((0, 3)))
    dec = decompose(_without_masks(seq), camera)
    assert dec.tracks == [] and dec.support is not None


def test_no_plane_at_all_gives_no_instances():
    # depth scattered at random over metres: no plane holds a useful share of it
    rng = np.random.default_rng(0)
    colors = rng.integers(0, 255, (1, 64, 64, 3), dtype=np.uint8)
    depths = rng.uniform(0.5, 3.0, (1, 64, 64)).astype(np.float32)
    seq = ArraySequence(colors, depths, K=np.array([[60.0, 0, 32], [0, 60, 32], [0, 0, 1]]))
    dec = decompose(seq, track_camera(seq).camera)
    assert dec.tracks == [] and dec.support is None and dec.dropped


@pytest.mark.parametrize(
    ("rgb", "name"),
    [((220, 30, 30), "red"), ((30, 200, 40), "green"), ((30, 40, 210), "blue"), ((240, 240, 240), "white"),
     ((20, 20, 20), "black"), ((128, 128, 128), "grey"), ((230, 220, 40), "yellow"), ((110, 60, 20), "brown")],
)
def test_colour_names(rgb, name):
    assert colour_name(np.tile(np.array(rgb, np.uint8), (50, 1))) == name


def _visible(mesh: trimesh.Trimesh, n=3000, seed=0) -> np.ndarray:
    """Points of the half of a surface facing -Y and +Z (roughly what an elevated camera sees)."""
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    normals = mesh.face_normals[faces]
    return pts[normals @ np.array([0.0, -0.7, 0.7]) > 0]


def test_shape_nouns():
    up = np.array([0.0, 0.0, 1.0])
    assert shape_noun(_visible(trimesh.creation.box([0.1, 0.08, 0.06])), up)[0] == "box"
    assert shape_noun(_visible(trimesh.creation.icosphere(3, radius=0.05)), up)[0] == "ball"
    assert shape_noun(_visible(trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)), up)[0] == "can"
    assert shape_noun(_visible(trimesh.creation.cylinder(radius=0.1, height=0.01, sections=64)), up)[0] == "plate"
    noun, desc = describe(np.tile(np.array([200, 30, 30], np.uint8), (10, 1)),
                          _visible(trimesh.creation.box([0.1, 0.08, 0.06])), up)
    assert noun == "red_box" and "cm" in desc


def test_object_standing_on_a_wider_board_is_its_own_instance():
    # seen from above, the board surrounds the can in the image: the can stands on it, it is not the board's floor
    board = (_box([0.18, 0.14, 0.02]), _still(make_pose(t=[0.0, 0.0, 0.01])))
    can = _can([0.0, 0.0, 0.07])
    seq, camera = _film([board, can], [[25, 25, 30], [230, 120, 170]])
    tracks = segment(_without_masks(seq), camera)
    truth = seq[0].mask
    assert len(tracks) == 2, [t.label for t in tracks]
    for i in (1, 2):  # at 128 px the can takes some of the board around its foot
        assert max(_iou(tr.masks[0], truth == i) for tr in tracks) > 0.6


def _tracker_with(pieces):
    """A tracker holding ``pieces``: per track, {frame: (N, 3) points} and one CIELAB colour."""
    from ovow.recon.segment import _Tracker

    tr = _Tracker(SegmentConfig())
    for frames, colour in pieces:
        tr.frames.append({t: np.ones((2, 2), bool) for t in frames})
        tr.centroids.append({t: p.mean(0) for t, p in frames.items()})
        tr.samples.append(dict(frames))
        tr.colours.append([np.asarray(colour, float)] * len(frames))
    return tr


def test_pieces_of_one_object_seen_apart_in_some_frames_are_joined():
    rng = np.random.default_rng(0)
    left = lambda t: rng.uniform([0, 0, 0], [0.05, 0.05, 0.05], (100, 3)) + [0.01 * t, 0, 0]  # noqa: E731
    right = lambda t: rng.uniform([0.055, 0, 0], [0.1, 0.05, 0.05], (100, 3)) + [0.01 * t, 0, 0]  # noqa: E731
    whole = {t: np.concatenate([left(t), right(t)]) for t in range(10)}
    # frames 0-9 the whole object; in frames 4-6 an occluder splits it and its right part is a track of its own
    first = {t: (left(t) if 4 <= t <= 6 else whole[t]) for t in range(10)}
    split = {t: right(t) for t in (4, 5, 6)}
    tr = _tracker_with([(first, [50, 20, 10]), (split, [52, 21, 9])])
    assert len(tr.merged()) == 1
    # the same piece in another colour is another object
    tr = _tracker_with([(first, [50, 20, 10]), (split, [50, -40, 60])])
    assert len(tr.merged()) == 2


def test_a_neighbour_whose_track_broke_off_is_not_a_piece_of_it():
    # a can before a bottle, hidden for 15 frames (a passing object took its pixels): its two tracks are one
    # can, reappearing where it was; the bottle, seen alone meanwhile, did not cover where the can was
    rng = np.random.default_rng(4)
    can = lambda: rng.uniform([0.0, 0.0, 0.0], [0.06, 0.06, 0.1], (100, 3))  # noqa: E731
    bottle = lambda: rng.uniform([-0.01, 0.065, 0.0], [0.07, 0.13, 0.25], (100, 3))  # noqa: E731
    early, late = {t: can() for t in range(0, 12)}, {t: can() for t in range(27, 40)}
    tr = _tracker_with([(early, [40, 30, 20]), ({t: bottle() for t in range(40)}, [45, 15, 35]),
                        (late, [41, 31, 20])])
    groups = tr.merged()
    assert len(groups) == 2
    assert sorted(len(g) for g in groups) == [25, 40]  # the can's 12 + 13 frames, the bottle's 40


def test_neighbours_seen_apart_in_every_frame_stay_two():
    rng = np.random.default_rng(1)
    a = {t: rng.uniform([0, 0, 0], [0.05, 0.05, 0.05], (100, 3)) for t in range(10)}
    b = {t: rng.uniform([0.055, 0, 0], [0.1, 0.05, 0.05], (100, 3)) for t in range(10)}
    tr = _tracker_with([(a, [50, 20, 10]), (b, [50, 20, 10])])  # same colour, touching, both always seen
    assert len(tr.merged()) == 2


def test_far_pieces_seen_as_one_later_are_joined():
    # a dumbbell's two weights, 15 cm apart: its bar is unseen in frames 0-4 (two tracks), seen from frame 5 on
    # (one component, given to the first weight's track)
    rng = np.random.default_rng(3)
    weight = lambda x: rng.uniform([x, 0, 0], [x + 0.04, 0.08, 0.08], (100, 3))  # noqa: E731
    bar = lambda: rng.uniform([0.04, 0.035, 0.035], [0.19, 0.045, 0.045], (40, 3))  # noqa: E731
    first = {t: (weight(0.0) if t < 5 else np.concatenate([weight(0.0), bar(), weight(0.19)])) for t in range(12)}
    second = {t: weight(0.19) for t in range(5)}
    tr = _tracker_with([(first, [50, 20, 10]), (second, [51, 20, 10])])
    assert len(tr.merged()) == 1
    # the same far apart but never seen as one: two objects whose second track ended (it left the view)
    alone = {t: weight(0.0) for t in range(12)}
    assert len(_tracker_with([(alone, [50, 20, 10]), (second, [51, 20, 10])]).merged()) == 2
    # seen as one later, but not keeping their distance while seen apart: a mover passing a neighbour
    passing = {t: weight(0.19 + 0.006 * t) for t in range(5)}
    assert len(_tracker_with([(first, [50, 20, 10]), (passing, [51, 20, 10])]).merged()) == 2


def test_pieces_of_a_turning_object_are_joined():
    # two parts of one object turning about the vertical: their offset turns, their distance stays
    rng = np.random.default_rng(2)

    def part(centre, t):
        a = 0.15 * t
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        return (rng.uniform(-0.025, 0.025, (100, 3)) + centre) @ rot.T

    left = {t: part([-0.03, 0, 0.03], t) for t in range(12)}
    right = {t: part([0.03, 0, 0.03], t) for t in range(12)}
    first = {t: (left[t] if t >= 6 else np.concatenate([left[t], right[t]])) for t in range(12)}
    split = {t: right[t] for t in range(6, 12)}
    tr = _tracker_with([(first, [50, 20, 10]), (split, [50, 20, 10])])
    assert len(tr.merged()) == 1


def test_flat_plate_on_the_table_is_found():
    # a 5 mm plate is within tau_plane of the table: its colour, rare on the table, and its level top find it
    plate = (_box([0.12, 0.09, 0.005]), _still(make_pose(t=[-0.08, 0.0, 0.0025])))
    can = _can([0.1, 0.05, 0.05])
    seq, camera = _film([plate, can], [[230, 200, 30], [40, 40, 200]])
    tracks = segment(_without_masks(seq), camera)
    truth = seq[0].mask
    assert len(tracks) == 2, [t.label for t in tracks]
    assert max(_iou(tr.masks[0], truth == 1) for tr in tracks) > 0.7
    # the same plate in the table's own colour: clean depth shows its 5 mm step ...
    seq, camera = _film([plate, can], [[150, 140, 120], [40, 40, 200]])
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 2, [t.label for t in tracks]
    assert max(_iou(tr.masks[0], truth == 1) for tr in tracks) > 0.7
    # ... a sensor's 1.5 mm of depth noise hides it: then it is the table
    rng = np.random.default_rng(0)
    depth = np.array([f.depth for f in seq])
    noisy = ArraySequence(np.array([f.color for f in seq]), depth + (depth > 0) * rng.normal(0, 0.0015, depth.shape),
                          K=seq.K)
    assert len(segment(noisy, camera)) == 1


def test_l_bracket_in_the_table_colour_is_one_object_with_its_flat_leg():
    # the demo's bracket: a 5 mm plate on the table (under tau_plane) and a leg standing at one end
    flat = trimesh.creation.box([0.1, 0.04, 0.005], transform=make_pose(t=[0.0, 0.0, 0.0025]))
    leg = trimesh.creation.box([0.005, 0.04, 0.05], transform=make_pose(t=[0.0475, 0.0, 0.025]))
    bracket = trimesh.boolean.union([flat, leg], engine="manifold")
    seq, camera = _film([(Mesh(bracket.vertices, bracket.faces), _still(make_pose(t=[-0.02, 0.0, 0.0])))],
                        [[160, 150, 130]], size=256)
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 1, [t.label for t in tracks]
    assert _iou(tracks[0].masks[0], seq[0].mask == 1) > 0.8


def test_object_cut_in_two_by_an_occluder_is_one_instance():
    # a long bar behind a tall box: two pieces of its colour, the gap between them is the box in front
    bar = (_box([0.3, 0.03, 0.03]), _still(make_pose(t=[0.0, 0.08, 0.015])))
    box = (_box([0.08, 0.04, 0.16]), _still(make_pose(t=[0.0, -0.06, 0.08])))
    seq, camera = _film([bar, box], [[40, 170, 40], [200, 40, 40]])
    tracks = segment(_without_masks(seq), camera)
    truth = seq[0].mask
    assert len(tracks) == 2, [t.label for t in tracks]
    assert max(_iou(tr.masks[0], truth == 1) for tr in tracks) > 0.65  # thin at 128 px; each piece alone is < 0.5
    # two blocks of that colour with only the table between them stay two
    blocks = [(_box([0.1, 0.06, 0.06]), _still(make_pose(t=[x, 0.08, 0.03]))) for x in (-0.11, 0.11)]
    seq, camera = _film(blocks, [[40, 170, 40], [40, 170, 40]])
    assert len(segment(_without_masks(seq), camera)) == 2


def test_table_seen_through_a_torus_is_not_its_floor():
    # the hole shows the table at the table's height and in its colours: not the torus's (a bowl's floor is)
    torus = (Mesh.from_trimesh(trimesh.creation.torus(0.06, 0.02)), _still(make_pose(t=[0.0, 0.0, 0.02])))
    seq, camera = _film([torus], [[200, 30, 30]])
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 1
    truth = seq[0].mask == 1
    assert _iou(tracks[0].masks[0], truth) > 0.85
    from scipy import ndimage

    # at 128 px the hole's rim pixels, at the torus's depth, still join it; its middle does not
    hole = ndimage.binary_fill_holes(truth) & ~truth
    assert hole.sum() > 50 and (tracks[0].masks[0] & hole).sum() < 0.7 * hole.sum()


def _column(parts, centre_xy=(0.0, 0.0), radius=0.035):
    """Cylinders of one radius stacked flush: [(height, rgb), ...] from the bottom up."""
    objects, colours, z = [], [], 0.0
    for height, rgb in parts:
        mesh = Mesh.from_trimesh(trimesh.creation.cylinder(radius=radius, height=height, sections=48))
        objects.append((mesh, _still(make_pose(t=[*centre_xy, z + height / 2]))))
        colours.append(rgb)
        z += height
    return objects, colours


def test_tube_standing_flush_on_a_can_of_another_lightness_is_its_own_instance():
    # no crease where they meet and colours only colour_edge_delta apart (brown on light grey): a level seam
    # with one colour above it and the other below is an object standing on another
    objects, colours = _column([(0.06, [190, 190, 185]), (0.07, [110, 65, 35])])
    seq, camera = _film(objects, colours, size=256)
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 2, [t.label for t in tracks]
    truth = seq[0].mask
    ious = [max(_iou(tr.masks[0], truth == i) for tr in tracks) for i in (1, 2)]
    assert ious[0] > 0.75 and ious[1] > 0.9, ious  # the lower can's edge pixels by the tube's foot go either way


def test_can_with_a_label_band_is_one_instance():
    # a band of another colour round an object has the object's colour above and below it: not stacked objects
    objects, colours = _column([(0.04, [180, 40, 40]), (0.05, [230, 230, 225]), (0.04, [180, 40, 40])])
    seq, camera = _film(objects, colours, size=256)
    tracks = segment(_without_masks(seq), camera)
    assert len(tracks) == 1, [t.label for t in tracks]
    assert _iou(tracks[0].masks[0], (seq[0].mask >= 1) & (seq[0].mask <= 3)) > 0.85


def test_a_component_covering_two_tracks_of_two_colours_is_split_between_them():
    # two touching objects seen apart in frames 0-1, then as one component (their seam missed in that frame)
    from ovow.recon.segment import _Tracker

    h, w = 20, 40
    yy, xx = np.mgrid[0:h, 0:w]
    world = np.stack([xx * 0.004, yy * 0.004, np.full((h, w), 0.05)], axis=-1)
    lab = np.where((xx < 20)[..., None], [60.0, 50.0, 30.0], [70.0, -40.0, -20.0])
    apart = np.where(xx < 20, 1, 2).astype(np.int32)
    tr = _Tracker(SegmentConfig())
    for t, labels in enumerate([apart, apart, np.ones((h, w), np.int32), apart]):
        tr.update(t, labels, world, lab)
    tracks = tr.merged()
    assert len(tracks) == 2
    for frames in tracks:
        assert sorted(frames) == [0, 1, 2, 3]
        assert (frames[2] == frames[0]).all()  # the merged frame's pixels went back to their own objects
    # one object of one colour seen in two pieces, then whole, is not split
    lab_one = np.broadcast_to([60.0, 50.0, 30.0], (h, w, 3))
    tr = _Tracker(SegmentConfig())
    for t, labels in enumerate([apart, apart, np.ones((h, w), np.int32)]):
        tr.update(t, labels, world, lab_one)
    assert any(frames[2].all() for frames in tr.frames)


def test_what_a_track_held_of_a_neighbour_before_they_were_told_apart_is_handed_back():
    # a still can (columns 0-9) and a tube 1 cm in front of it coming closer, 1 mm a frame (columns 10-19); in
    # frames 0-4 the tube's inside (columns 10-14) is in the can's component, from frame 5 on in the tube's
    from ovow.recon.segment import hand_back

    T, h, w = 8, 12, 20
    yy, xx = np.mgrid[0:h, 0:w]
    depths = [np.where(xx < 10, 1.0, 0.99 - 0.001 * t) for t in range(T)]

    def world_of(t, depth):
        return np.stack([xx * 0.005, yy * 0.005, depth], axis=-1)

    def tracks_of(cut):
        can = {t: xx < (cut if t < 5 else 10) for t in range(T)}
        return [can, {t: xx >= (cut if t < 5 else 10) for t in range(T)}]

    red_brown = [np.where((xx < 10)[..., None], [200, 30, 30], [110, 70, 40]).astype(np.uint8)] * T
    can, tube = hand_back(tracks_of(15), depths, red_brown, world_of, 5, SegmentConfig())
    for t in range(T):
        assert (can[t] == (xx < 10)).all() and (tube[t] == (xx >= 10)).all(), t
    # the tube's inside in the can's colour: nothing says it is not the can's (colour decides with geometry)
    all_red = [np.full((h, w, 3), [200, 30, 30], np.uint8)] * T
    can, tube = hand_back(tracks_of(15), depths, all_red, world_of, 5, SegmentConfig())
    assert all((can[t] == (xx < 15)).all() for t in range(5))
    # a can's own pixels stay: the same tracks told apart from the start are left as they are, under a
    # sensor's depth noise too (4 mm)
    noisy = [z + np.random.default_rng(t).normal(0.0, 0.004, z.shape) for t, z in enumerate(depths)]
    for frames in (depths, noisy):
        can, tube = hand_back(tracks_of(10), frames, red_brown, world_of, 5, SegmentConfig())
        assert all((can[t] == (xx < 10)).all() and (tube[t] == (xx >= 10)).all() for t in range(T))


def test_distinct_colours_touching_at_a_few_pixels_are_not_joined():
    # two colour regions meeting at a flat seam are one object (a print), unless the seam is only a few
    # pixels long: a bottle's edge behind a can's rim says nothing about them being one
    from scipy import ndimage

    from ovow.recon.components import _split_by_colour

    h, w = 40, 60
    cfg = SegmentConfig()
    points = np.zeros((h, w, 3))
    points[..., 2] = 0.7
    normals = np.zeros((h, w, 3))  # no normals: the seam's bend comes from its depth step (none here)
    height = np.full((h, w), 0.05)
    lab = np.zeros((h, w, 3), np.float32)
    lab[:, :30] = [50, 60, 40]
    lab[:, 30:] = [50, -40, -30]
    whole = np.zeros((h, w), bool)
    whole[5:35, 5:55] = True  # two colours side by side along a 30 px seam
    assert len(_split_by_colour(whole, lab, points, normals, height, cfg, ndimage)) == 1
    corner = np.zeros((h, w), bool)
    corner[5:20, 10:30] = True  # ... or meeting at one corner: 2 px of seam
    corner[19:35, 30:50] = True
    assert len(_split_by_colour(corner, lab, points, normals, height, cfg, ndimage)) == 2


def test_a_large_object_seen_in_other_pieces_each_frame_is_one_track():
    # a tray seen whole, then only its left rim (frames 7-9) while a new track shows its right rim (from frame 8):
    # the right rim is far from the left one, but lies where the tray was seen a frame or two before
    rng = np.random.default_rng(3)
    left = lambda: rng.uniform([0.0, 0.0, 0.0], [0.02, 0.2, 0.03], (100, 3))  # noqa: E731
    right = lambda: rng.uniform([0.18, 0.0, 0.0], [0.2, 0.2, 0.03], (100, 3))  # noqa: E731
    whole = lambda: rng.uniform([0.0, 0.0, 0.0], [0.2, 0.2, 0.03], (300, 3))  # noqa: E731
    tray = {t: (whole() if t <= 7 else left()) for t in range(10)}
    rim = {t: right() for t in range(8, 16)}
    assert len(_tracker_with([(tray, [50, 20, 10]), (rim, [50, 20, 10])]).merged()) == 1
    # an object that appears beside it is not part of it
    beside = {t: rng.uniform([0.26, 0.0, 0.0], [0.3, 0.2, 0.03], (100, 3)) for t in range(8, 16)}
    assert len(_tracker_with([(tray, [50, 20, 10]), (beside, [50, 20, 10])]).merged()) == 2


def test_the_level_seam_not_the_colour_parts_an_object_from_what_it_stands_on():
    # the front of a brown tube standing flush on a grey can, seen square on: a tongue of the can's grey
    # (a blurred edge, a shadow) reaches three rows above the seam; the seam's height, not colour, parts them
    from scipy import ndimage

    from ovow.recon.components import _split_by_colour

    h, w = 40, 30
    rows = np.arange(h)[:, None].repeat(w, 1)
    height = 0.13 - rows * 0.0025  # 2.5 mm a row: the seam below row 21 is at 7.6 cm
    points = np.zeros((h, w, 3))
    points[..., 2] = 0.7
    lab = np.zeros((h, w, 3), np.float32)
    lab[rows < 22] = [30, 15, 25]
    lab[rows >= 22] = [80, 0, 0]
    lab[19:22, 8:20] = [80, 0, 0]
    parts = _split_by_colour(np.ones((h, w), bool), lab, points, np.zeros((h, w, 3)), height, SegmentConfig(), ndimage)
    assert len(parts) == 2
    lower = max(parts, key=lambda p: p[-1].sum())
    assert not lower[:20].any()  # the tongue's upper rows are the tube's


def test_a_can_before_a_bottle_of_a_like_colour_is_its_own_instance():
    # a red can standing in front of an orange bottle, its foot hidden by a box: the can reaches no higher
    # than the bottle and not as low, as a cup's inner wall would, but it stands in front of the bottle
    # (a depth edge where they meet), so it is not seen inside it (suite 4d seed 9)
    bottle = (_box([0.08, 0.06, 0.26]), _still(make_pose(t=[-0.03, 0.06, 0.13])))
    front = (_box([0.07, 0.04, 0.065]), _still(make_pose(t=[0.02, -0.075, 0.0325])))
    seq, camera = _film([bottle, _can([0.02, -0.015, 0.05]), front], [[190, 110, 40], [180, 40, 40], [60, 90, 160]],
                        size=256)
    dec = decompose(_without_masks(seq), camera)
    can = np.stack([f.mask == 2 for f in seq])
    assert max(_iou(tr.masks, can) for tr in dec.tracks) > 0.9  # 0.17, inside the bottle's mask, before


@pytest.mark.parametrize("yaw", [90.0, 120.0])
def test_a_dumbbell_seen_along_its_bar_is_one_instance(yaw):
    # the library's dumbbell (suite 4d's) turned to point its bar at the camera: the bar runs into the near
    # weight behind its rim, a depth jump parts them, one colour and a contact of a bar's width join them
    # (neck_width); without that rule they are two
    from ovow.synth.assets import library_asset

    shape = library_asset("dumbbell", np.random.default_rng(0)).mesh
    pose = make_pose(t=[0.0, 0.0, shape.extents[2] / 2])
    pose[:3, :3] = trimesh.transformations.rotation_matrix(np.radians(yaw), [0, 0, 1])[:3, :3]
    seq, camera = _film([(Mesh(shape.vertices, shape.faces), _still(pose))], [[40, 80, 200]], size=256)
    dec = decompose(_without_masks(seq), camera)
    assert len(dec.tracks) == 1 and _iou(dec.tracks[0].masks[0], seq[0].mask == 1) > 0.9
    assert len(decompose(_without_masks(seq), camera, SegmentConfig(neck_width=0.0)).tracks) == 2


def test_objects_of_one_colour_one_behind_the_other_stay_two():
    # the neck rule joins what touches along a bar's width only: one object partly behind another of its
    # colour meets it along the front one's outline, side by side or at a corner
    blue = [[40, 80, 200], [40, 80, 200]]
    for objects in ([_can([-0.02, -0.04, 0.05]), _can([0.03, 0.05, 0.05])],
                    [(_box([0.08, 0.04, 0.06]), _still(make_pose(t=[0.0, -0.05, 0.03]))),
                     (_box([0.08, 0.04, 0.12]), _still(make_pose(t=[0.05, 0.05, 0.06])))],
                    [(_box([0.06, 0.06, 0.06]), _still(make_pose(t=[-0.04, -0.04, 0.03]))),
                     (_box([0.06, 0.06, 0.10]), _still(make_pose(t=[0.035, 0.06, 0.05])))]):
        seq, camera = _film(objects, blue, size=256)
        assert len(decompose(_without_masks(seq), camera).tracks) == 2


def test_the_anchor_is_not_a_frame_where_the_mask_took_in_a_neighbour():
    # a found mask is largest where it swallowed a neighbour (a tube passing before a can): its points span
    # both, and a mesh built from that frame spans them too; the anchor is the largest steady-sized mask
    T = 6
    near, far = _can([0.0, -0.1, 0.05]), _can([0.0, 0.12, 0.05])
    seq, camera = _film([(near[0], _still(near[1][0], T)), (far[0], _still(far[1][0], T))], [[200, 60, 40], [60, 60, 200]],
                        n_frames=T)
    masks = np.stack([f.mask == 2 for f in seq])
    front = np.stack([f.mask == 1 for f in seq])
    masks[1:3] |= front[1:3]  # two frames merged with the can in front, whose own track misses them
    assert int(np.argmax(masks.reshape(T, -1).sum(1))) in (1, 2)
    front_track = {t: front[t] for t in (0, 3, 4, 5)}
    for tracks in ([{t: masks[t] for t in range(T)}, front_track], [{t: masks[t] for t in range(T)}]):
        took, anchor, _ = _anchor_of(seq, camera, masks, tracks)
        assert took[1] > 0.3 and took[2] > 0.3 if len(tracks) == 2 else not took.any()
        assert anchor not in (1, 2)  # with the front can's track, and on its extent alone without it


def _anchor_of(seq, camera, masks, tracks):
    """(took_in share of the first track, anchor, extent ratios) of full-resolution tracks."""
    from ovow.recon.segment import mask_span, steady_anchor, took_in

    T = len(seq)
    cfg = SegmentConfig()
    took = took_in(tracks, np.array([f.depth for f in seq]), cfg)[0]
    spans = np.array([mask_span(seq[t].depth, camera.K[t], camera.camera_to_world(t), masks[t]) for t in range(T)])
    return took, steady_anchor(masks.reshape(T, -1).sum(1), spans, took, cfg), spans / np.median(spans)


def test_the_anchor_is_where_an_object_hidden_in_most_frames_is_seen_whole():
    # a long box hidden at one end by a box in front, which moves off in the last two frames: seen whole it
    # spans much more than its median (suite 4d seed 7's bracket); the pixels it gains were the front box's,
    # but nearer: they are revealed, not taken in, and the anchor is a whole view
    T = 6
    back = (_box([0.24, 0.05, 0.06]), _still(make_pose(t=[0.0, 0.1, 0.03]), T))
    front_poses = np.stack([make_pose(t=[0.07 if t < 4 else 0.32, 0.03, 0.08]) for t in range(T)])
    seq, camera = _film([back, (_box([0.12, 0.05, 0.16]), front_poses)], [[60, 60, 200], [200, 60, 40]], n_frames=T)
    masks = np.stack([f.mask == 1 for f in seq])
    front = np.stack([f.mask == 2 for f in seq])
    took, anchor, ratio = _anchor_of(seq, camera, masks, [{t: masks[t] for t in range(T)}, {t: front[t] for t in range(T)}])
    assert ratio[4] > 1.25 and ratio[5] > 1.25  # the old extent rule alone left the whole views out
    assert took.max() < 0.1 and anchor in (4, 5)


def test_the_table_seen_through_a_mug_handle_is_not_the_mug():
    # the hole of the handle's loop lies behind the handle all round its edge: it stays open. Filled, the table
    # seen through it joined the mug where their colours are alike (suite 4d seed 10: a brown checker through a
    # red mug's handle; here a mug of the table's colour), the mask's outline drew a blob where the handle is a
    # loop, and the tracker pulled the handle onto it. A tray's or a cup's floor, level with the table but meeting
    # its far wall without a step, is still filled
    from scipy import ndimage

    from ovow.synth.assets import library_asset

    shape = library_asset("mug", np.random.default_rng(0)).mesh
    seq, camera = _film([(Mesh(shape.vertices, shape.faces), _still(make_pose(t=[0.0, 0.0, shape.extents[2] / 2])))],
                        [[130, 115, 95]], size=512)
    truth = seq[0].mask == 1
    loop = ndimage.binary_fill_holes(truth) & ~truth
    assert loop.sum() > 30  # the loop is seen open
    dec = decompose(_without_masks(seq), camera)
    assert len(dec.tracks) == 1
    mask = dec.tracks[0].masks[0]
    assert (mask & loop).sum() < 0.1 * loop.sum(), ((mask & loop).sum(), loop.sum())
    assert _iou(mask, truth) > 0.9
    for noun in ("tray", "bowl"):
        shape = library_asset(noun, np.random.default_rng(0)).mesh
        seq, camera = _film([(Mesh(shape.vertices, shape.faces), _still(make_pose(t=[0.0, 0.0, shape.extents[2] / 2])))],
                            [[130, 115, 95]], size=512)
        dec = decompose(_without_masks(seq), camera)
        assert len(dec.tracks) == 1 and _iou(dec.tracks[0].masks[0], seq[0].mask == 1) > 0.9, noun
