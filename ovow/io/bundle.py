"""Scene bundles: a folder that holds one :class:`ovow.Scene` exactly.

Layout (schema version :data:`VERSION`)::

    scene/
      scene.json          everything but large arrays, human readable
      arrays.npz          camera K and extrinsics, poses, deforming vertices, env map
      meshes/000.ply      one binary PLY per instance (float64 vertices, RGBA, uv)
      meshes/000.png      texture, only for textured instances

File names come from instance *indices*, never from labels, and every path read from
``scene.json`` is checked to stay inside the bundle, so a hostile bundle cannot make
ovow read or write elsewhere. Arrays load with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np

from ovow.errors import BundleError, SceneValidationError
from ovow.io.atomic import atomic_dir
from ovow.io.ply import read_ply, write_ply
from ovow.scene import Camera, Ground, Instance, Lighting, Mesh, Scene, thaw

FORMAT = "ovow-scene"
VERSION = 1
#: refuse a scene.json larger than this (bytes): metadata, not data
MAX_JSON_BYTES = 64 * 2**20
#: refuse an array member that would unpack to more than this (bytes)
MAX_ARRAY_BYTES = 8 * 2**30
SCENE_JSON = "scene.json"
ARRAYS = "arrays.npz"


def is_bundle(path: str | Path) -> bool:
    """True when ``path`` is a folder holding a ``scene.json``."""
    return (Path(path) / SCENE_JSON).is_file()


def save_bundle(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` as a bundle folder at ``path`` (atomic; replaces an older bundle there)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "camera/K": scene.camera.K,
        "camera/world_to_camera": scene.camera.world_to_camera,
    }
    if scene.lighting.environment is not None:
        arrays["lighting/environment"] = scene.lighting.environment
    records = []
    with atomic_dir(path, replace_if=is_bundle) as tmp:
        (tmp / "meshes").mkdir()
        for i, inst in enumerate(scene.instances):
            mesh_rel = f"meshes/{i:03d}.ply"
            write_ply(tmp / mesh_rel, inst.mesh.vertices, inst.mesh.faces, inst.mesh.vertex_colors, inst.mesh.uv)
            record = {
                "label": inst.label,
                "motion": inst.motion.value,
                "description": inst.description,
                "mesh": mesh_rel,
                "density": inst.density,
                "mass": inst.mass,
                "friction": inst.friction,
                "watertight": inst.mesh.watertight,
                "n_vertices": len(inst.mesh.vertices),
                "n_faces": len(inst.mesh.faces),
            }
            if inst.mesh.texture is not None:
                import cv2

                tex_rel = f"meshes/{i:03d}.png"
                ok = cv2.imwrite(str(tmp / tex_rel), inst.mesh.texture[:, :, ::-1])
                if not ok:
                    raise BundleError(f"could not write texture of instance {inst.label!r}")
                record["texture"] = tex_rel
            arrays[f"poses/{i:03d}"] = inst.poses
            if inst.vertices is not None:
                arrays[f"vertices/{i:03d}"] = inst.vertices
            records.append(record)
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "fps": scene.fps,
            "n_frames": scene.n_frames,
            "camera": {"width": scene.camera.width, "height": scene.camera.height},
            "ground": {"normal": scene.ground.normal.tolist(), "offset": scene.ground.offset},
            "lighting": {
                "ambient": scene.lighting.ambient.tolist(),
                "sun_direction": scene.lighting.sun_direction.tolist(),
                "environment": scene.lighting.environment is not None,
            },
            "instances": records,
            "meta": thaw(scene.meta),
        }
        (tmp / SCENE_JSON).write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n", encoding="utf-8")
        np.savez(tmp / ARRAYS, **arrays)
    return path


def _inside(root: Path, rel: object, what: str) -> Path:
    """Resolve a relative path from scene.json, refusing anything that leaves the bundle."""
    if not isinstance(rel, str) or not rel:
        raise BundleError(f"{root / SCENE_JSON}: {what} must be a relative path string, got {rel!r}")
    pure = PurePosixPath(rel)
    if pure.is_absolute() or ".." in pure.parts or "\\" in rel or ":" in rel:
        raise BundleError(f"{root / SCENE_JSON}: {what} {rel!r} points outside the bundle; refusing to read it")
    full = (root / pure).resolve()
    if root.resolve() not in full.parents:
        raise BundleError(f"{root / SCENE_JSON}: {what} {rel!r} resolves outside the bundle; refusing to read it")
    return full


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if info.file_size > MAX_ARRAY_BYTES:
                    raise BundleError(f"{path}: member {info.filename} claims {info.file_size} bytes; refusing")
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise BundleError(f"bundle file {path} is missing; the bundle is incomplete (save it again)") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise BundleError(f"bundle file {path} is corrupt ({exc}); save the scene again") from exc


def load_bundle(path: str | Path) -> Scene:
    """Read a bundle written by :func:`save_bundle`. Raises :class:`BundleError` naming the bad file."""
    root = Path(path)
    if not root.is_dir():
        raise BundleError(f"{root} is not a scene bundle folder (expected a folder with {SCENE_JSON})")
    jpath = root / SCENE_JSON
    if not jpath.is_file():
        raise BundleError(f"{jpath} is missing: {root} is not a scene bundle (create one with `ovow recon` or Scene.save)")
    # a symlinked scene.json or arrays.npz could point anywhere: both must resolve inside too
    _inside(root, SCENE_JSON, SCENE_JSON)
    if jpath.stat().st_size > MAX_JSON_BYTES:
        raise BundleError(f"{jpath} is larger than {MAX_JSON_BYTES} bytes; refusing to parse it")
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{jpath} is not valid JSON ({exc}); the bundle is corrupt") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BundleError(f"{jpath} is not an ovow scene (missing \"format\": \"{FORMAT}\")")
    version = doc.get("version")
    if not isinstance(version, int) or version < 1:
        raise BundleError(f"{jpath}: bad schema version {version!r}")
    if version > VERSION:
        raise BundleError(
            f"{jpath} was written by a newer ovow (schema version {version}, this ovow reads up to "
            f"{VERSION}); upgrade ovow: pip install -U ovow"
        )
    arrays = _load_arrays(_inside(root, ARRAYS, ARRAYS))
    try:
        return _scene_from(doc, arrays, root)
    except SceneValidationError as exc:
        raise BundleError(f"{jpath} describes an invalid scene: {exc}") from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{jpath} or {ARRAYS} is incomplete or malformed ({type(exc).__name__}: {exc})") from exc


def _array(arrays: dict[str, np.ndarray], key: str, root: Path) -> np.ndarray:
    if key not in arrays:
        raise BundleError(f"{root / ARRAYS} has no array {key!r}; the bundle is incomplete")
    return arrays[key]


def _scene_from(doc: dict, arrays: dict[str, np.ndarray], root: Path) -> Scene:
    instances, problems = [], []
    records = doc["instances"]
    if not isinstance(records, list):
        raise BundleError(f"{root / SCENE_JSON}: 'instances' must be a list")
    for i, rec in enumerate(records):
        mesh_path = _inside(root, rec["mesh"], f"instances[{i}].mesh")
        ply = read_ply(mesh_path)
        texture = None
        if rec.get("texture"):
            import cv2

            tex_path = _inside(root, rec["texture"], f"instances[{i}].texture")
            img = cv2.imread(str(tex_path), cv2.IMREAD_COLOR)
            if img is None:
                raise BundleError(f"texture {tex_path} is missing or not an image; the bundle is corrupt")
            texture = img[:, :, ::-1]
        try:
            mesh = Mesh(ply["vertices"], ply["faces"], vertex_colors=ply["colors"], uv=ply["uv"], texture=texture)
            instances.append(
                Instance(
                    label=rec["label"],
                    motion=rec["motion"],
                    mesh=mesh,
                    poses=_array(arrays, f"poses/{i:03d}", root),
                    vertices=arrays.get(f"vertices/{i:03d}"),
                    density=rec.get("density", 500.0),
                    mass=rec.get("mass"),
                    friction=rec.get("friction", 0.8),
                    description=rec.get("description", ""),
                )
            )
        except SceneValidationError as exc:
            # keep going, so one error lists the problems of every instance
            problems += [f"instances[{i}]: {p}" for p in exc.problems]
    if problems:
        raise SceneValidationError(problems)
    cam = doc["camera"]
    camera = Camera(
        _array(arrays, "camera/K", root),
        _array(arrays, "camera/world_to_camera", root),
        cam["width"],
        cam["height"],
    )
    light = doc.get("lighting", {})
    lighting = Lighting(
        environment=arrays.get("lighting/environment"),
        ambient=light.get("ambient", [0.4, 0.4, 0.4]),
        sun_direction=light.get("sun_direction", Lighting().sun_direction),
    )
    ground = Ground(doc["ground"]["normal"], doc["ground"]["offset"])
    scene = Scene(tuple(instances), camera, ground, lighting, fps=doc["fps"], meta=doc.get("meta", {}))
    if doc.get("n_frames") not in (None, scene.n_frames):
        raise BundleError(f"{root / SCENE_JSON} says n_frames={doc['n_frames']} but the arrays hold {scene.n_frames}")
    return scene
