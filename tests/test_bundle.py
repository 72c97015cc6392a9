"""Scene bundles: exact round trip (property test), versioning, missing / corrupt / hostile files, atomic saves."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import ovow
from ovow.errors import BundleError, OvowError
from ovow.io import bundle
from ovow.scene import Camera, Ground, Instance, Lighting, Mesh, Motion, Scene, thaw
from ovow.synth.toy import toy_scene


def _same_array(a, b, what: str) -> None:
    assert (a is None) == (b is None), what
    if a is not None:
        assert a.dtype == b.dtype and a.shape == b.shape, what
        np.testing.assert_array_equal(a, b, err_msg=what)


def assert_same_scene(a: Scene, b: Scene) -> None:
    """Exact equality of everything a scene holds (arrays bit for bit, dtypes included)."""
    assert (a.fps, a.n_frames, a.labels) == (b.fps, b.n_frames, b.labels)
    assert thaw(a.meta) == thaw(b.meta)
    assert (a.camera.width, a.camera.height) == (b.camera.width, b.camera.height)
    _same_array(a.camera.K, b.camera.K, "camera.K")
    _same_array(a.camera.world_to_camera, b.camera.world_to_camera, "camera.world_to_camera")
    _same_array(a.ground.normal, b.ground.normal, "ground.normal")
    assert a.ground.offset == b.ground.offset
    for name in ("environment", "ambient", "sun_direction"):
        _same_array(getattr(a.lighting, name), getattr(b.lighting, name), f"lighting.{name}")
    for x, y in zip(a.instances, b.instances):
        assert (x.label, x.motion, x.description, x.density, x.mass, x.friction) == (
            y.label, y.motion, y.description, y.density, y.mass, y.friction)
        for name in ("vertices", "faces", "vertex_colors", "uv", "texture"):
            _same_array(getattr(x.mesh, name), getattr(y.mesh, name), f"{x.label}.mesh.{name}")
        assert x.mesh.watertight == y.mesh.watertight
        _same_array(x.poses, y.poses, f"{x.label}.poses")
        _same_array(x.vertices, y.vertices, f"{x.label}.vertices")


# --------------------------------------------------------------------------- property test

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**60), 2**60) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
_label_chars = st.text(alphabet="abcxyzü-:<>*? 0", min_size=1, max_size=8)


def _random_pose(rng: np.random.Generator, n: int) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    T[:, :3, 3] = rng.normal(scale=2.0, size=(n, 3))
    return T


def _random_mesh(kind: str, appearance: str, rng: np.random.Generator) -> Mesh:
    tm = {
        "box": lambda: trimesh.creation.box(rng.uniform(0.01, 1.0, 3)),
        "sphere": lambda: trimesh.creation.icosphere(subdivisions=1, radius=rng.uniform(0.01, 1.0)),
        "cylinder": lambda: trimesh.creation.cylinder(radius=rng.uniform(0.01, 0.5), height=rng.uniform(0.01, 1), sections=7),
    }[kind]()
    V = len(tm.vertices)
    colors = rng.integers(0, 256, (V, 4), dtype=np.uint8) if appearance in ("colors", "both") else None
    uv = texture = None
    if appearance in ("texture", "both"):
        uv = rng.random((V, 2))
        texture = rng.integers(0, 256, tuple(rng.integers(1, 9, 2)) + (3,), dtype=np.uint8)
    return Mesh(tm.vertices + rng.normal(scale=1e-3, size=(V, 3)), tm.faces, vertex_colors=colors, uv=uv, texture=texture)


@st.composite
def scenes(draw) -> Scene:
    T = draw(st.integers(1, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    instances = []
    for i in range(draw(st.integers(0, 3))):
        motion = draw(st.sampled_from(list(Motion)))
        mesh = _random_mesh(draw(st.sampled_from(["box", "sphere", "cylinder"])),
                            draw(st.sampled_from(["none", "colors", "texture", "both"])), rng)
        poses = _random_pose(rng, T)
        if motion == Motion.STATIC:
            poses = np.repeat(poses[:1], T, axis=0)
        vertices = None
        if motion == Motion.DEFORMABLE:
            vertices = mesh.vertices[None] * rng.uniform(0.8, 1.2, (T, 1, 3))
        instances.append(Instance(
            f"{draw(_label_chars)}_{i}", motion, mesh, poses, vertices=vertices,
            density=float(rng.uniform(1, 5000)), mass=draw(st.none() | st.floats(1e-3, 1e3)),
            friction=float(rng.uniform(0, 2)), description=draw(st.text(max_size=12)),
        ))
    K = np.array([[rng.uniform(50, 2000), 0, rng.uniform(0, 640)], [0, rng.uniform(50, 2000), rng.uniform(0, 480)], [0, 0, 1]])
    camera = Camera(np.repeat(K[None], T, axis=0), _random_pose(rng, T), draw(st.integers(1, 4096)), draw(st.integers(1, 4096)))
    env = rng.random(tuple(rng.integers(1, 6, 2)) + (3,)).astype(np.float32) if draw(st.booleans()) else None
    lighting = Lighting(environment=env, ambient=rng.random(3), sun_direction=rng.normal(size=3))
    ground = Ground(rng.normal(size=3), float(rng.normal()))
    meta = draw(st.dictionaries(st.text(max_size=6), _json, max_size=4))
    return Scene(tuple(instances), camera, ground, lighting, fps=draw(st.floats(0.1, 240)), meta=meta)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_random_scenes_round_trip_exactly(scene):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bundle"
        scene.save(path)
        assert_same_scene(scene, ovow.load(path))


# --------------------------------------------------------------------------- versions, missing and corrupt files


@pytest.fixture
def saved(tmp_path) -> Path:
    """A bundle whose first instance is textured (so there is a texture file to break)."""
    scene = toy_scene(4, "rigid", n_objects=2, seed=1)
    first = scene.instances[0]
    rng = np.random.default_rng(0)
    mesh = Mesh(first.mesh.vertices, first.mesh.faces, uv=rng.random((len(first.mesh.vertices), 2)),
                texture=rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    scene = scene.with_instances([Instance(first.label, first.motion, mesh, first.poses), *scene.instances[1:]])
    scene.save(tmp_path / "b")
    assert_same_scene(scene, ovow.load(tmp_path / "b"))
    return tmp_path / "b"


def _edit_json(path: Path, change) -> None:
    doc = json.loads((path / "scene.json").read_text())
    change(doc)
    (path / "scene.json").write_text(json.dumps(doc))


def test_newer_schema_version_says_upgrade(saved):
    _edit_json(saved, lambda d: d.update(version=bundle.VERSION + 1))
    with pytest.raises(BundleError, match=r"scene\.json was written by a newer ovow \(schema version 2.*pip install -U ovow"):
        ovow.load(saved)
    _edit_json(saved, lambda d: d.update(version="one"))
    with pytest.raises(BundleError, match="bad schema version 'one'"):
        ovow.load(saved)
    _edit_json(saved, lambda d: d.update(format="other", version=1))
    with pytest.raises(BundleError, match="is not an ovow scene"):
        ovow.load(saved)


@pytest.mark.parametrize("name", ["scene.json", "arrays.npz", "meshes/001.ply", "meshes/000.png"])
def test_missing_file_is_named(saved, name):
    (saved / name).unlink()
    with pytest.raises(BundleError) as info:
        ovow.load(saved)
    assert str(saved / name) in str(info.value)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("scene.json", b"{not json", "is not valid JSON"),
        ("scene.json", b"\xff\xfe\x00", "is not valid JSON"),
        ("arrays.npz", b"PK\x03\x04garbage", "is corrupt"),
        ("meshes/001.ply", b"ply\nformat ascii 1.0\nend_header\n", "only binary_little_endian"),
        ("meshes/001.ply", b"solid stl\n", "is not a PLY file"),
        ("meshes/000.png", b"\x89PNG\r\n\x1a\nbroken", "is missing or not an image"),
    ],
)
def test_corrupt_file_is_named(saved, name, content, message):
    (saved / name).write_bytes(content)
    with pytest.raises(BundleError, match=message) as info:
        ovow.load(saved)
    assert str(saved / name) in str(info.value)


def test_truncated_and_inconsistent_data(saved):
    ply = saved / "meshes" / "001.ply"
    ply.write_bytes(ply.read_bytes()[:-7])
    with pytest.raises(BundleError, match=r"001\.ply is truncated or padded"):
        ovow.load(saved)


def test_invalid_instances_are_all_reported(saved):
    def spoil(doc):
        doc["instances"][0]["motion"] = "wobbly"
        doc["instances"][1]["density"] = -5

    _edit_json(saved, spoil)
    with pytest.raises(BundleError) as info:
        ovow.load(saved)
    text = str(info.value)
    assert "scene.json describes an invalid scene" in text
    assert "instances[0]: instance 'box_0'.motion must be one of static/rigid/deformable" in text
    assert "instances[1]: instance 'cylinder_1'.density must be finite and > 0, got -5.0" in text


def test_inconsistent_json_is_refused(saved):
    _edit_json(saved, lambda d: d.update(n_frames=99))
    with pytest.raises(BundleError, match="says n_frames=99 but the arrays hold 4"):
        ovow.load(saved)
    _edit_json(saved, lambda d: (d.update(n_frames=4), d["instances"][0].pop("label")))
    with pytest.raises(BundleError, match="incomplete or malformed"):
        ovow.load(saved)
    _edit_json(saved, lambda d: d.update(instances={"a": 1}))
    with pytest.raises(BundleError, match="'instances' must be a list"):
        ovow.load(saved)
    arrays = dict(np.load(saved / "arrays.npz"))
    arrays["poses/000"] = arrays["poses/000"][:2]
    np.savez(saved / "arrays.npz", **arrays)
    _edit_json(saved, lambda d: None)
    with pytest.raises(BundleError):
        ovow.load(saved)


# --------------------------------------------------------------------------- hostile bundles


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("label", "../../evil", "not safe as a file name"),
        ("label", "/etc/passwd", "not safe as a file name"),
        ("mesh", "../outside.ply", "points outside the bundle"),
        ("mesh", "meshes/../../outside.ply", "points outside the bundle"),
        ("mesh", "OUTSIDE_ABS", "points outside the bundle"),
        ("mesh", "meshes\\..\\..\\outside.ply", "points outside the bundle"),
        ("mesh", "C:/outside.ply", "points outside the bundle"),
        ("mesh", "", "must be a relative path string"),
        ("mesh", 7, "must be a relative path string"),
        ("texture", "../outside.png", "points outside the bundle"),
    ],
)
def test_hostile_paths_never_leave_the_bundle(saved, field, value, message):
    outside = saved.parent / "outside.ply"
    outside.write_bytes((saved / "meshes" / "001.ply").read_bytes())  # a valid mesh, so only the path is refused
    value = str(outside) if value == "OUTSIDE_ABS" else value
    _edit_json(saved, lambda d: d["instances"][0].update({field: value}))
    before = _tree(saved.parent)
    with pytest.raises(BundleError, match=message):
        ovow.load(saved)
    assert _tree(saved.parent) == before  # loading writes nothing anywhere


@pytest.mark.parametrize("name", ["meshes/000.ply", "arrays.npz", "scene.json"])
def test_symlinks_out_of_the_bundle_are_refused(saved, name):
    outside = saved.parent / ("copy_" + Path(name).name)
    os.replace(saved / name, outside)
    os.symlink(outside, saved / name)
    with pytest.raises(BundleError, match="resolves outside the bundle"):
        ovow.load(saved)


def test_huge_sizes_are_refused_before_reading(saved, monkeypatch):
    ply = saved / "meshes" / "001.ply"
    data = ply.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = [b"element vertex 1000000000000" if ln.startswith(b"element vertex") else ln for ln in head.split(b"\n")]
    ply.write_bytes(b"\n".join(lines) + b"end_header\n" + body)
    with pytest.raises(BundleError, match="sane counts"):
        ovow.load(saved)
    ply.write_bytes(data)
    monkeypatch.setattr(bundle, "MAX_ARRAY_BYTES", 64)
    with pytest.raises(BundleError, match=r"member .* claims \d+ bytes; refusing"):
        ovow.load(saved)
    monkeypatch.setattr(bundle, "MAX_JSON_BYTES", 100)
    with pytest.raises(BundleError, match=r"scene\.json is larger than 100 bytes"):
        ovow.load(saved)


def test_pickled_arrays_are_not_unpickled(saved):
    arrays = dict(np.load(saved / "arrays.npz"))
    arrays["poses/000"] = np.array([{"evil": 1}], dtype=object)
    np.savez(saved / "arrays.npz", **arrays)
    with pytest.raises(BundleError, match="corrupt"):
        ovow.load(saved)


# --------------------------------------------------------------------------- saving


def test_files_are_named_by_index_not_label(tmp_path):
    scene = toy_scene(2, "static", n_objects=2)
    a, b = scene.instances
    scene = scene.with_instances([Instance("my mug: <big>?*", a.motion, a.mesh, a.poses), b])
    scene.save(tmp_path / "b")
    assert _tree(tmp_path / "b") == {"scene.json", "arrays.npz", "meshes", "meshes/000.ply", "meshes/001.ply"}
    assert ovow.load(tmp_path / "b").labels == ["my mug: <big>?*", b.label]
    # the PLY is standard: trimesh reads the same geometry
    tm = trimesh.load(tmp_path / "b" / "meshes" / "000.ply", process=False)
    np.testing.assert_allclose(tm.vertices, a.mesh.vertices)
    np.testing.assert_array_equal(tm.faces, a.mesh.faces)


def test_save_is_atomic_and_never_clobbers(tmp_path, monkeypatch):
    scene = toy_scene(3, "rigid")
    target = tmp_path / "out"
    calls = []

    def failing(*args, **kwargs):
        calls.append(args)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return real(*args, **kwargs)

    real = bundle.write_ply
    monkeypatch.setattr(bundle, "write_ply", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        scene.save(target)
    assert _tree(tmp_path) == set()  # no half-written bundle, no temporary folder
    monkeypatch.setattr(bundle, "write_ply", real)
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "notes.txt").write_text("mine")
    with pytest.raises(OvowError, match="exists and is not empty"):
        scene.save(tmp_path / "user")
    assert (tmp_path / "user" / "notes.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OvowError, match="exists and is a file"):
        scene.save(tmp_path / "file")
    scene.save(target)
    other = toy_scene(2, "static", n_objects=1)
    other.save(target)  # an existing bundle is replaced
    assert_same_scene(other, ovow.load(target))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    (tmp_path / "empty").mkdir()
    scene.save(tmp_path / "empty")
    assert bundle.is_bundle(tmp_path / "empty")


def test_not_a_bundle(tmp_path):
    with pytest.raises(BundleError, match="is not a scene bundle folder"):
        ovow.load(tmp_path / "nothing")
    (tmp_path / "dir").mkdir()
    with pytest.raises(BundleError, match=r"scene\.json is missing"):
        ovow.load(tmp_path / "dir")
