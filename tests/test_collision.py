"""Collision hulls (CoACD, cache, timeout fallback), mass properties, and label sanitising."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from ovow import Instance, Mesh
from ovow.errors import SceneValidationError
from ovow.export.collision import PRESETS, collision_report, decompose, scene_hulls
from ovow.export.inertia import mass_properties
from ovow.export.names import MAX_NAME_LENGTH, safe_filename, safe_name, unique_safe_names
from ovow.scene import edges_watertight, make_pose
from ovow.synth.toy import toy_scene

IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _torus() -> Mesh:
    t = trimesh.creation.torus(0.1, 0.03, major_sections=32, minor_sections=12)
    return Mesh(t.vertices, t.faces)


def _instance(mesh: Mesh, **kw) -> Instance:
    return Instance("thing_0", "static", mesh, np.eye(4)[None], **kw)


# --------------------------------------------------------------------------- names


@pytest.mark.parametrize("label", ['<a "b">', "Ñandú_0", "日本_1", "x" * 200, "1st box", "a b", "a-b", "mug_0"])
def test_safe_name_is_an_identifier_and_stable(label):
    name = safe_name(label)
    assert IDENT.fullmatch(name) and len(name) <= MAX_NAME_LENGTH
    assert safe_name(label) == name
    stem = safe_filename(label)
    assert re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", stem) and len(stem) <= MAX_NAME_LENGTH


def test_plain_labels_are_kept():
    assert safe_name("red_mug_0") == "red_mug_0"
    assert safe_filename("red_mug_0") == "red_mug_0"


def test_labels_that_sanitise_alike_get_distinct_names():
    labels = ["a b", "a-b", "a.b", "a_b", "日本", "中国", "x" * 200, "x" * 199 + "y"]
    names = unique_safe_names(labels)
    assert len(set(names.values())) == len(labels)
    assert names == unique_safe_names(reversed(labels))  # independent of order


@settings(max_examples=200, deadline=None)
@given(st.text(min_size=1, max_size=220))
def test_any_text_gives_a_valid_name(label):
    assert IDENT.fullmatch(safe_name(label))
    assert not safe_filename(label).startswith((".", "-"))


def test_scene_rejects_path_labels_with_a_clear_message():
    mesh = Mesh(*(lambda b: (b.vertices, b.faces))(trimesh.creation.box([0.1] * 3)))
    with pytest.raises(SceneValidationError, match="not safe as a file name"):
        Instance("../x", "static", mesh, np.eye(4)[None])


# --------------------------------------------------------------------------- hulls


def _assert_convex_closed(hulls):
    for v, f in hulls:
        assert edges_watertight(f)
        tm = trimesh.Trimesh(v, f, process=False)
        assert tm.volume > 0
        assert tm.convex_hull.volume == pytest.approx(tm.volume, rel=1e-6)


def test_convex_mesh_skips_coacd(tmp_path):
    hs = decompose(toy_scene(1, "static", 1).instances[0].mesh, "default", cache_dir=tmp_path)
    assert hs.method == "convex_hull" and hs.n_hulls == 1 and hs.fallback_reason is None
    _assert_convex_closed(hs.hulls)


def test_coacd_follows_the_shape_and_is_cached(tmp_path):
    mesh = _torus()
    hs = decompose(mesh, "fast", cache_dir=tmp_path)
    assert hs.method == "coacd" and hs.n_hulls > 2 and not hs.cached
    _assert_convex_closed(hs.hulls)
    # the hulls cover the torus: their total volume is at least the torus volume
    assert sum(trimesh.Trimesh(v, f).volume for v, f in hs.hulls) >= 0.95 * mesh.volume
    again = decompose(mesh, "fast", cache_dir=tmp_path)
    assert again.cached and again.method == "coacd"
    for (v0, f0), (v1, f1) in zip(hs.hulls, again.hulls):
        np.testing.assert_array_equal(v0, v1)
        np.testing.assert_array_equal(f0, f1)
    # another preset is another cache entry
    assert not decompose(mesh, replace(PRESETS["fast"], threshold=0.15), cache_dir=tmp_path).cached


def test_timeout_falls_back_explicitly(tmp_path):
    preset = replace(PRESETS["fine"], timeout_s=0.05)
    hs = decompose(_torus(), preset, cache_dir=tmp_path)
    assert hs.method == "convex_hull_fallback" and hs.n_hulls == 1
    assert "limit" in hs.fallback_reason
    again = decompose(_torus(), preset, cache_dir=tmp_path)  # the same limit would time out again: cached
    assert again.cached and again.fallback_reason == hs.fallback_reason
    report = collision_report({"torus_0": hs})
    assert report["fallbacks"] == ["torus_0"]
    assert report["objects"]["torus_0"]["fallback_reason"] == hs.fallback_reason


def test_scene_hulls_in_parallel_by_label(tmp_path):
    scene = toy_scene(2, "rigid", 3)
    torus = _torus()
    instances = [replace(scene.instances[0], mesh=torus), replace(scene.instances[1], mesh=torus), scene.instances[2]]
    scene = scene.with_instances(instances)
    hulls = scene_hulls(scene, "fast", cache_dir=tmp_path, workers=2)
    assert set(hulls) == set(scene.labels)
    assert hulls["box_0"].method == "coacd" and hulls["box_0"].n_hulls == hulls["cylinder_1"].n_hulls
    assert hulls["sphere_2"].method == "convex_hull"


def test_no_cache_writes_nothing(tmp_path):
    decompose(toy_scene(1, "static", 1).instances[0].mesh, "hull", cache_dir=False)
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- mass properties


def test_box_mass_properties_match_the_formula():
    a, b, c = 0.1, 0.2, 0.3
    box = trimesh.creation.box([a, b, c])
    props = mass_properties(_instance(Mesh(box.vertices, box.faces), density=800.0))
    m = 800.0 * a * b * c
    assert props.mass == pytest.approx(m) and props.method == "mesh"
    np.testing.assert_allclose(props.com, 0, atol=1e-12)
    np.testing.assert_allclose(props.inertia, m / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b]), rtol=1e-9)


def test_full_tensor_follows_rotation_and_offset():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -0.5, 0.7]).as_matrix()
    box = trimesh.creation.box([0.1, 0.2, 0.3])
    plain = mass_properties(_instance(Mesh(box.vertices, box.faces), mass=2.0))
    box.apply_transform(make_pose(R, [0.05, -0.02, 0.1]))
    moved = mass_properties(_instance(Mesh(box.vertices, box.faces), mass=2.0))
    assert moved.mass == 2.0
    np.testing.assert_allclose(moved.com, [0.05, -0.02, 0.1], atol=1e-12)
    np.testing.assert_allclose(moved.inertia, R @ plain.inertia @ R.T, atol=1e-12)
    assert np.abs(moved.inertia - np.diag(np.diag(moved.inertia))).max() > 1e-4  # really a full tensor


def test_thin_and_open_meshes_are_guarded():
    import mujoco

    tiny = trimesh.creation.box([0.02, 0.02, 1e-6])
    assert mass_properties(_instance(Mesh(tiny.vertices, tiny.faces))).method.startswith("box")
    sheet = trimesh.creation.box([0.2, 0.2, 1e-5])
    props = mass_properties(_instance(Mesh(sheet.vertices, sheet.faces)))
    assert props.method == "mesh+min_inertia"
    a, b, c = props.principal
    assert a + b > c and a > 0
    # MuJoCo accepts the guarded inertia (A + B >= C, positive eigenvalues)
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b", explicitinertial=True, mass=props.mass, ipos=props.com.tolist())
    tensor = props.inertia
    body.fullinertia = [tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1], tensor[0, 2], tensor[1, 2]]
    body.add_freejoint()
    assert spec.compile().body_mass[1] == pytest.approx(props.mass)
    box = trimesh.creation.box([0.1, 0.1, 0.1])
    opened = Mesh(box.vertices, box.faces[:-1])
    assert mass_properties(_instance(opened)).method == "convex_hull"
    assert mass_properties(_instance(opened)).volume == pytest.approx(1e-3)
