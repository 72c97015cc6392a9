"""The real single RGB-D frames in shared/data/real-tabletop: objects found, table as ground, stable.

Counts per scene (shared/data/README.md): scene0-3 are approximate by eye ("~10"), so the
range accepted there is one more than the README (one object split in two, or a miscount)
down to one less than the CPU segmenter finds today, which is itself short of the README
by the joins it is known to make (docs/real_tabletop.md: objects touching at the same depth
stay one instance, a can in a bowl joins the bowl). scene4 and scene5 are exact counts (4 and
3), and are found exactly. A regression that joins or splits more than that fails.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ovow
from ovow.recon.camera import track_camera
from ovow.recon.segment import decompose

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real-tabletop"
if not DATA.is_dir():  # the working tree may sit elsewhere; the data folder is fixed
    DATA = Path("/work/shared/data/real-tabletop")

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="real-tabletop data not present")

#: scene -> (README count, fewest accepted, most accepted); known joins: scene1 the soup can with
#: the small can; scene2 the can stacked on the meat can (in the pipeline); scene2 and scene3 the can
#: inside the teal bowl; scene3 the drill with the mug
COUNTS = {"scene0": (10, 9, 11), "scene1": (10, 8, 11), "scene2": (9, 6, 10), "scene3": (10, 7, 11),
          "scene4": (4, 4, 4), "scene5": (3, 3, 3)}
#: scenes whose reconstruction stays still in MuJoCo: all of them (docs/real_tabletop.md; scene2-3's box cut
#: off by the image's top edge and bottle whose lower half has no depth stand on flat feet, physics/foot.py)
STABLE = sorted(COUNTS)


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_objects_found(name):
    seq = ovow.open_sequence(DATA / name)
    camera = track_camera(seq).camera
    dec = decompose(seq, camera)
    _, lo, hi = COUNTS[name]
    assert lo <= len(dec.tracks) <= hi, [t.label for t in dec.tracks]
    assert len({t.label for t in dec.tracks}) == len(dec.tracks)
    # every instance sits on the support plane (the table), above it
    K = seq.K
    depth = seq[0].depth
    for tr in dec.tracks:
        r, c = np.nonzero(tr.masks[0])
        z = depth[r, c]
        pts = np.stack([(c - K[0, 2]) / K[0, 0] * z, (r - K[1, 2]) / K[1, 1] * z, z], axis=1)
        h = dec.support.distance(pts)
        assert np.percentile(h, 50) > 0 and np.percentile(h, 3) < 0.1, tr.label


def test_chair_behind_the_table_is_not_an_object():
    seq = ovow.open_sequence(DATA / "scene4")
    dec = decompose(seq, track_camera(seq).camera)
    # the chair fills the top right of the image (rows < 150, columns 280..620): no instance lies there,
    # not even a small piece of its seat at the table's height
    for tr in dec.tracks:
        r, c = np.nonzero(tr.masks[0])
        assert ((r < 150) & (c > 280)).mean() < 0.5, tr.label


def test_floor_is_not_the_support_in_scene5():
    seq = ovow.open_sequence(DATA / "scene5")
    dec = decompose(seq, track_camera(seq).camera)
    assert len(dec.planes) >= 2  # table top and floor
    centre = np.zeros((1, 3))  # camera 0 = world
    assert dec.support is min(dec.planes, key=lambda p: abs(p.distance(centre)[0]))
    # the table legs stand on the floor under the table: not objects
    for tr in dec.tracks:
        r, _ = np.nonzero(tr.masks[0])
        assert r.mean() < 400, tr.label


def test_bowl_floor_belongs_to_the_bowl():
    seq = ovow.open_sequence(DATA / "scene0")
    dec = decompose(seq, track_camera(seq).camera)
    # the teal bowl's floor (its middle in the image) lies at the table's height, yet is the bowl's;
    # so is the white bowl's; the table between the objects is no one's
    owners = [[tr.label for tr in dec.tracks if tr.masks[0][r, c]] for r, c in ((375, 228), (375, 420), (300, 330))]
    assert len(owners[0]) == 1 and len(owners[1]) == 1 and owners[0] != owners[1]
    assert owners[2] == []


def test_no_spurious_blob_in_scene5():
    seq = ovow.open_sequence(DATA / "scene5")
    dec = decompose(seq, track_camera(seq).camera)
    # the three containers are large; nothing small (a speck of glare on the table) survives
    assert min(int(tr.masks[0].sum()) for tr in dec.tracks) > 2000


@pytest.mark.slow
@pytest.mark.parametrize("name", STABLE)
def test_real_scene_reconstructs_assembles_and_stays_still(name, tmp_path, monkeypatch):
    monkeypatch.setenv("OVOW_CACHE", str(tmp_path / "cache"))
    scene = ovow.reconstruct(DATA / name)
    _, lo, hi = COUNTS[name]
    assert lo <= len(scene.instances) <= hi
    assert scene.ground.is_aligned
    assert all(inst.mesh.watertight for inst in scene.instances)
    report = ovow.verify(scene)  # as in docs/real_tabletop.md
    assert report.stable, [(o.label, o.max_displacement) for o in report.objects if not o.stable]


def test_meat_can_under_the_soup_can_reaches_back_under_all_of_it():
    """scene3: the soup can stands on the meat can and hides its top. The space under all of the soup
    can (its lid, seen high above the meat can, tells its footprint) is the meat can's: 363 cm^3 (true
    about 470); held up under the soup can's seen front only it was a 192 cm^3 wedge and the soup can
    fell off it backwards in MuJoCo."""
    import trimesh

    from ovow.recon.geometry import transform
    from ovow.recon.mesh import reconstruct_mesh

    seq = ovow.open_sequence(DATA / "scene3")
    camera = track_camera(seq).camera
    dec = decompose(seq, camera)

    def centre(track):
        r, c = np.nonzero(track.masks[0])
        return np.array([r.mean(), c.mean()])

    meat = min(dec.tracks, key=lambda tr: np.linalg.norm(centre(tr) - [261, 158]))  # the blue can, bottom left
    assert np.linalg.norm(centre(meat) - [261, 158]) < 15
    mesh, pose = reconstruct_mesh(seq, camera, meat.masks, 0, support=dec.support.ground())
    assert trimesh.Trimesh(transform(mesh.vertices, pose), mesh.faces).volume > 300e-6
