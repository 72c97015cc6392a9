"""The one data model of ovow: ``Scene``, ``Instance``, ``Mesh``, ``Camera``, ``Ground``, ``Lighting``.

Conventions (written once, here; readers and exporters check them at the edges):

- Units are SI: metres, seconds, kilograms. World is **Z up**; after physics assembly
  the ground is the plane z = 0 and gravity points along -Z.
- Poses are **object-to-world** homogeneous transforms, ``(T, 4, 4)`` float64, one per
  video frame: ``x_world = poses[t] @ [x_object, 1]``.
- The camera follows **OpenCV**: +X right, +Y down, +Z forward (looking direction);
  ``world_to_camera[t]`` maps world points into the camera frame of frame ``t`` and
  ``K[t]`` projects camera points to pixels (pixel centres at integer coordinates).
- An object seen in camera frame with pose ``T_cam`` has world pose
  ``inv(world_to_camera[t]) @ T_cam`` (paper eq. 9).
- Deformable instances carry ``vertices`` ``(T, V, 3)`` in the object frame with one
  topology (``mesh.faces``) for all frames; their world mesh at frame t is
  ``poses[t]`` applied to ``vertices[t]`` (paper eq. 11).
- Frame ``t`` is the video frame index; time is ``t / fps`` seconds.

Everything is immutable: arrays are copied and made read-only at construction, and
changes are made with :func:`dataclasses.replace` (which re-validates).
"""

from __future__ import annotations

import dataclasses
import enum
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from ovow.errors import SceneValidationError

#: density used when an instance gives neither density nor mass (kg/m^3): a typical
#: household object (wood, filled plastic, ceramics with air inside: 300-900).
DEFAULT_DENSITY = 500.0
#: sliding friction coefficient used when an instance gives none (MuJoCo's default is 1).
DEFAULT_FRICTION = 0.8
#: tolerance on ``R.T @ R - I`` for rotations (poses are float64; 1e-6 allows float32 input).
ROTATION_TOL = 1e-5
#: longest label accepted; labels are used (sanitised) as file and prim names.
MAX_LABEL_LENGTH = 200

_UNSAFE_LABEL = re.compile(r"[/\\\x00-\x1f\x7f]")


class Motion(str, enum.Enum):
    """Motion class of an instance (paper section 3.1)."""

    STATIC = "static"
    RIGID = "rigid"
    DEFORMABLE = "deformable"

    def __str__(self) -> str:
        return self.value


# --------------------------------------------------------------------------- helpers


def _array(value, dtype, name: str, problems: list[str]) -> np.ndarray | None:
    """Convert to a read-only array of ``dtype``; records a problem instead of raising."""
    if value is None:
        return None
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        problems.append(f"{name}: cannot be read as {np.dtype(dtype).name} array ({exc})")
        return None
    arr.setflags(write=False)
    return arr


def _check_shape(arr: np.ndarray | None, shape: tuple, name: str, problems: list[str]) -> bool:
    """``shape`` may hold None for any size. Returns True when the shape matches."""
    if arr is None:
        return False
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        problems.append(f"{name} must be {want}, got {tuple(arr.shape)}")
        return False
    return True


def _check_finite(arr: np.ndarray | None, name: str, problems: list[str]) -> None:
    if arr is not None and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        problems.append(f"{name} has {bad} non-finite value(s) (NaN or inf)")


def _check_se3(poses: np.ndarray, name: str, problems: list[str]) -> None:
    """Rotation blocks orthonormal with det +1, last row [0, 0, 0, 1]."""
    if not poses.size or not np.isfinite(poses).all():
        return  # already reported (no frames, or non-finite values)
    R = poses[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ROTATION_TOL) | (det < 0))
    if bad.size:
        problems.append(
            f"{name}: rotation block not orthonormal with det +1 at frame(s) "
            f"{bad[:5].tolist()}{'...' if bad.size > 5 else ''} (max |R^T R - I| = {err.max():.2e})"
        )
    last = np.abs(poses[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    if last > 1e-9:
        problems.append(f"{name}: last row must be [0, 0, 0, 1] (max deviation {last:.2e})")


def _freeze(value: Any) -> Any:
    """Deep read-only copy of JSON-like metadata (dict -> mappingproxy, list -> tuple)."""
    if isinstance(value, Mapping):
        return MappingProxyType({str(k): _freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return _freeze(value.tolist())
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise TypeError(f"meta values must be JSON-like (dict, list, str, number, bool, None), got {type(value).__name__}")


def thaw(value: Any) -> Any:
    """Mutable plain-Python copy of frozen metadata (mappingproxy -> dict, tuple -> list)."""
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


def edges_watertight(faces: np.ndarray) -> bool:
    """True when every undirected edge is shared by exactly two faces, consistently oriented.

    This is the closed-2-manifold test for a triangle soup: each directed edge appears
    once and its reverse once.
    """
    if len(faces) == 0:
        return False
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    if (directed[:, 0] == directed[:, 1]).any():
        return False
    n = int(faces.max()) + 1
    key = directed[:, 0].astype(np.int64) * n + directed[:, 1]
    rev = directed[:, 1].astype(np.int64) * n + directed[:, 0]
    key_sorted = np.sort(key)
    if (np.diff(key_sorted) == 0).any():  # a directed edge used twice: non-manifold or flipped
        return False
    return bool(np.isin(rev, key_sorted, assume_unique=False).all())


# --------------------------------------------------------------------------- Mesh


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in an object frame (metres), with optional appearance.

    Parameters
    ----------
    vertices : (V, 3) float64, object frame, metres
    faces : (F, 3) int64, counter-clockwise seen from outside (outward normals)
    vertex_colors : (V, 4) uint8 RGBA, optional
    uv : (V, 2) float64 texture coordinates in [0, 1], optional (needs ``texture``)
    texture : (H, W, 3) uint8 RGB image, optional (needs ``uv``)

    ``watertight`` is computed at construction (closed, oriented 2-manifold).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    watertight: bool = field(init=False)

    def __post_init__(self):
        problems = self._problems("mesh")
        if problems:
            raise SceneValidationError(problems, "mesh")

    def _problems(self, name: str) -> list[str]:
        problems: list[str] = []
        set_ = object.__setattr__
        vertices = _array(self.vertices, np.float64, f"{name}.vertices", problems)
        faces = _array(self.faces, np.int64, f"{name}.faces", problems)
        set_(self, "vertices", vertices)
        set_(self, "faces", faces)
        colors = self.vertex_colors
        if colors is not None:
            colors = np.asarray(colors)
            if colors.dtype.kind == "f":  # accept floats in [0, 1]
                colors = np.clip(np.round(colors * 255.0), 0, 255)
            if colors.ndim == 2 and colors.shape[1] == 3:
                colors = np.concatenate([colors, np.full((len(colors), 1), 255)], axis=1)
        set_(self, "vertex_colors", _array(colors, np.uint8, f"{name}.vertex_colors", problems))
        set_(self, "uv", _array(self.uv, np.float64, f"{name}.uv", problems))
        set_(self, "texture", _array(self.texture, np.uint8, f"{name}.texture", problems))
        set_(self, "watertight", False)
        if _check_shape(vertices, (None, 3), f"{name}.vertices", problems):
            _check_finite(vertices, f"{name}.vertices", problems)
            if len(vertices) < 4:
                problems.append(f"{name}.vertices: a solid needs at least 4 vertices, got {len(vertices)}")
        if _check_shape(faces, (None, 3), f"{name}.faces", problems) and vertices is not None:
            if len(faces) == 0:
                problems.append(f"{name}.faces is empty")
            elif faces.min() < 0 or faces.max() >= len(vertices):
                problems.append(
                    f"{name}.faces index vertices outside 0..{len(vertices) - 1} "
                    f"(min {faces.min()}, max {faces.max()})"
                )
            else:
                set_(self, "watertight", edges_watertight(faces))
        nv = 0 if vertices is None else len(vertices)
        if self.vertex_colors is not None:
            _check_shape(self.vertex_colors, (nv, 4), f"{name}.vertex_colors", problems)
        if (self.uv is None) != (self.texture is None):
            problems.append(f"{name}: uv and texture go together; give both or neither")
        if self.uv is not None:
            if _check_shape(self.uv, (nv, 2), f"{name}.uv", problems):
                _check_finite(self.uv, f"{name}.uv", problems)
        if self.texture is not None:
            _check_shape(self.texture, (None, None, 3), f"{name}.texture", problems)
        return problems

    # -- derived quantities (computed on demand, never stored)
    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: min and max corner of the axis-aligned box, object frame."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def volume(self) -> float:
        """Signed volume (m^3) by the divergence theorem; positive for outward faces."""
        tri = self.vertices[self.faces]
        return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)

    def to_trimesh(self, vertices: np.ndarray | None = None):
        """A ``trimesh.Trimesh`` (process=False, so vertex order is kept)."""
        import trimesh

        mesh = trimesh.Trimesh(
            vertices=self.vertices if vertices is None else vertices,
            faces=self.faces,
            vertex_colors=self.vertex_colors,
            process=False,
        )
        return mesh

    @classmethod
    def from_trimesh(cls, mesh) -> Mesh:
        """From a ``trimesh.Trimesh``, keeping vertex colours when it has them."""
        colors = None
        if getattr(mesh.visual, "kind", None) == "vertex":
            colors = np.asarray(mesh.visual.vertex_colors)
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), vertex_colors=colors)

    def with_vertices(self, vertices: np.ndarray) -> Mesh:
        """The same topology and appearance with new vertex positions."""
        return dataclasses.replace(self, vertices=vertices)


# --------------------------------------------------------------------------- Instance


@dataclass(frozen=True, eq=False)
class Instance:
    """One physically separate object of the scene.

    Parameters
    ----------
    label : unique ``<noun>_<index>`` name, e.g. ``red_mug_0``; safe as a file name
    motion : :class:`Motion` (a string "static" / "rigid" / "deformable" is accepted)
    mesh : :class:`Mesh`, watertight, object frame, metres
    poses : (T, 4, 4) float64, object-to-world, SE(3); static objects have one pose repeated
    vertices : (T, V, 3) float64, object frame, deformables only (one topology = mesh.faces)
    density : kg/m^3 (ignored when ``mass`` is given); default :data:`DEFAULT_DENSITY`
    mass : kg, optional; overrides density
    friction : sliding friction coefficient
    description : free text (e.g. from a labeller: "red ceramic mug")
    """

    label: str
    motion: Motion
    mesh: Mesh
    poses: np.ndarray
    vertices: np.ndarray | None = None
    density: float = DEFAULT_DENSITY
    mass: float | None = None
    friction: float = DEFAULT_FRICTION
    description: str = ""

    def __post_init__(self):
        problems = self._problems()
        if problems:
            raise SceneValidationError(problems, f"instance {self.label!r}")

    def _problems(self) -> list[str]:
        name = f"instance {self.label!r}"
        problems = label_problems(self.label)
        try:
            object.__setattr__(self, "motion", Motion(self.motion))
        except ValueError:
            problems.append(f"{name}.motion must be one of static/rigid/deformable, got {self.motion!r}")
        if not isinstance(self.mesh, Mesh):
            problems.append(f"{name}.mesh must be an ovow.Mesh, got {type(self.mesh).__name__}")
            return problems
        poses = _array(self.poses, np.float64, f"{name}.poses", problems)
        object.__setattr__(self, "poses", poses)
        if _check_shape(poses, (None, 4, 4), f"{name}.poses", problems):
            if len(poses) == 0:
                problems.append(f"{name}.poses has no frames")
            _check_finite(poses, f"{name}.poses", problems)
            _check_se3(poses, f"{name}.poses", problems)
        verts = _array(self.vertices, np.float64, f"{name}.vertices", problems)
        object.__setattr__(self, "vertices", verts)
        if self.motion == Motion.DEFORMABLE:
            if verts is None:
                problems.append(f"{name}.vertices (T, V, 3) is required for a deformable instance")
            elif poses is not None and _check_shape(
                verts, (len(poses), len(self.mesh.vertices), 3), f"{name}.vertices", problems
            ):
                _check_finite(verts, f"{name}.vertices", problems)
        elif verts is not None:
            problems.append(f"{name}.vertices is only for deformable instances (motion is {self.motion})")
        if self.motion == Motion.STATIC and poses is not None and len(poses) > 1 and np.isfinite(poses).all():
            drift = np.abs(poses - poses[:1]).max()
            if drift > 1e-9:
                problems.append(f"{name}.poses: a static instance has one pose for all frames (differs by {drift:.2e})")
        for attr, positive in (("density", True), ("mass", True), ("friction", False)):
            value = getattr(self, attr)
            if value is None:
                continue
            try:
                value = float(value)
            except (TypeError, ValueError):
                problems.append(f"{name}.{attr} must be a number, got {value!r}")
                continue
            object.__setattr__(self, attr, value)
            if not np.isfinite(value) or value < 0 or (positive and value == 0):
                problems.append(f"{name}.{attr} must be finite and {'> 0' if positive else '>= 0'}, got {value}")
        if not isinstance(self.description, str):
            problems.append(f"{name}.description must be a string")
        return problems

    @property
    def n_frames(self) -> int:
        return len(self.poses)

    def local_vertices(self, t: int) -> np.ndarray:
        """(V, 3) object-frame vertices at frame t (the template for rigid/static)."""
        return self.mesh.vertices if self.vertices is None else self.vertices[t]

    def world_vertices(self, t: int) -> np.ndarray:
        """(V, 3) world vertices at frame t."""
        v = self.local_vertices(t)
        pose = self.poses[t]
        return v @ pose[:3, :3].T + pose[:3, 3]

    def effective_mass(self) -> float:
        """Mass in kg: ``mass`` if given, else ``density`` times the mesh volume."""
        if self.mass is not None:
            return self.mass
        return self.density * abs(self.mesh.volume)


def label_problems(label: Any) -> list[str]:
    """Why ``label`` is not a valid instance label (empty list when it is)."""
    if not isinstance(label, str):
        return [f"label must be a string, got {type(label).__name__}"]
    problems = []
    if not label.strip():
        problems.append("label is empty")
    if len(label) > MAX_LABEL_LENGTH:
        problems.append(f"label {label[:20]!r}... is {len(label)} characters; at most {MAX_LABEL_LENGTH}")
    if _UNSAFE_LABEL.search(label) or label in (".", "..") or label.startswith("."):
        problems.append(
            f"label {label!r} is not safe as a file name: no '/', '\\', control characters "
            "or leading '.'; use the form <noun>_<index>, e.g. 'mug_0'"
        )
    return problems


# --------------------------------------------------------------------------- Camera, Ground, Lighting


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole camera per frame, OpenCV convention (+X right, +Y down, +Z forward).

    Parameters
    ----------
    K : (T, 3, 3) float64 intrinsics (a single (3, 3) is broadcast when ``n_frames`` given)
    world_to_camera : (T, 4, 4) float64, SE(3)
    width, height : image size in pixels
    """

    K: np.ndarray
    world_to_camera: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        problems = self._problems()
        if problems:
            raise SceneValidationError(problems, "camera")

    def _problems(self) -> list[str]:
        problems: list[str] = []
        K = _array(self.K, np.float64, "camera.K", problems)
        E = _array(self.world_to_camera, np.float64, "camera.world_to_camera", problems)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "world_to_camera", E)
        if _check_shape(K, (None, 3, 3), "camera.K", problems):
            _check_finite(K, "camera.K", problems)
            if len(K) and np.isfinite(K).all():
                if (K[:, 0, 0] <= 0).any() or (K[:, 1, 1] <= 0).any():
                    problems.append("camera.K: focal lengths fx, fy must be > 0")
                if np.abs(K[:, 2] - [0.0, 0.0, 1.0]).max() > 1e-9:
                    problems.append("camera.K: last row must be [0, 0, 1]")
        if _check_shape(E, (None, 4, 4), "camera.world_to_camera", problems):
            if len(E) == 0:
                problems.append("camera.world_to_camera has no frames; a scene needs at least one")
            _check_finite(E, "camera.world_to_camera", problems)
            _check_se3(E, "camera.world_to_camera", problems)
            if K is not None and K.ndim == 3 and len(K) != len(E):
                problems.append(f"camera.K has {len(K)} frames but world_to_camera has {len(E)}")
        for attr in ("width", "height"):
            value = getattr(self, attr)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                problems.append(f"camera.{attr} must be a positive integer, got {value!r}")
            else:
                object.__setattr__(self, attr, int(value))
        return problems

    @classmethod
    def static(cls, K, n_frames: int, width: int, height: int, world_to_camera=None) -> Camera:
        """A camera that does not move: one K and one extrinsic repeated over ``n_frames``."""
        K = np.broadcast_to(np.asarray(K, np.float64), (n_frames, 3, 3))
        E = np.eye(4) if world_to_camera is None else np.asarray(world_to_camera, np.float64)
        return cls(K, np.broadcast_to(E, (n_frames, 4, 4)), width, height)

    @property
    def n_frames(self) -> int:
        return len(self.world_to_camera)

    def camera_to_world(self, t: int) -> np.ndarray:
        """(4, 4) camera-to-world transform of frame t."""
        return invert_se3(self.world_to_camera[t])

    @property
    def centers(self) -> np.ndarray:
        """(T, 3) camera centres in world."""
        R = self.world_to_camera[:, :3, :3]
        t = self.world_to_camera[:, :3, 3]
        return -np.einsum("tji,tj->ti", R, t)

    def project(self, points_world: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) (along +Z of the camera) of world points at frame t."""
        E = self.world_to_camera[t]
        pc = points_world @ E[:3, :3].T + E[:3, 3]
        z = pc[:, 2]
        uvw = pc @ self.K[t].T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, z


@dataclass(frozen=True, eq=False)
class Ground:
    """The support plane ``normal . x + offset = 0`` in world, normal pointing up (away from the floor).

    After :func:`ovow.physics.assemble` the world is gravity aligned: normal (0, 0, 1), offset 0.
    """

    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    offset: float = 0.0

    def __post_init__(self):
        problems: list[str] = []
        n = _array(self.normal, np.float64, "ground.normal", problems)
        if _check_shape(n, (3,), "ground.normal", problems):
            _check_finite(n, "ground.normal", problems)
            norm = float(np.linalg.norm(n)) if np.isfinite(n).all() else 0.0
            if norm < 1e-9:
                problems.append("ground.normal must be a non-zero vector")
            elif abs(norm - 1.0) > 1e-12:
                # an already unit normal is kept as is: normalising twice can change the last
                # bit, and a bundle must load exactly what was saved
                n = n / norm
                n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        try:
            offset = float(self.offset)
            if not np.isfinite(offset):
                problems.append("ground.offset must be finite")
            object.__setattr__(self, "offset", offset)
        except (TypeError, ValueError):
            problems.append(f"ground.offset must be a number, got {self.offset!r}")
        if problems:
            raise SceneValidationError(problems, "ground")

    @property
    def is_aligned(self) -> bool:
        """True when the ground is z = 0 with +Z up (the world after assembly)."""
        return bool(np.allclose(self.normal, [0, 0, 1], atol=1e-9) and abs(self.offset) < 1e-9)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance of world points (N, 3) to the plane, positive above."""
        return points @ self.normal + self.offset


@dataclass(frozen=True, eq=False)
class Lighting:
    """Scene lighting: an optional equirectangular environment map plus a key light.

    Parameters
    ----------
    environment : (H, W, 3) float32 linear RGB radiance, equirectangular (longitude
        along W, +Z up at row 0), or None when none was recovered
    ambient : (3,) float64 linear RGB, the average radiance (used where maps are not)
    sun_direction : (3,) float64 unit vector in world pointing *towards* the key light
    """

    environment: np.ndarray | None = None
    ambient: np.ndarray = field(default_factory=lambda: np.array([0.4, 0.4, 0.4]))
    sun_direction: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.3, 0.9]) / np.linalg.norm([0.3, -0.3, 0.9]))

    def __post_init__(self):
        problems: list[str] = []
        env = _array(self.environment, np.float32, "lighting.environment", problems)
        if env is not None and _check_shape(env, (None, None, 3), "lighting.environment", problems):
            _check_finite(env, "lighting.environment", problems)
        object.__setattr__(self, "environment", env)
        amb = _array(self.ambient, np.float64, "lighting.ambient", problems)
        if _check_shape(amb, (3,), "lighting.ambient", problems):
            _check_finite(amb, "lighting.ambient", problems)
        object.__setattr__(self, "ambient", amb)
        sun = _array(self.sun_direction, np.float64, "lighting.sun_direction", problems)
        if _check_shape(sun, (3,), "lighting.sun_direction", problems):
            _check_finite(sun, "lighting.sun_direction", problems)
        object.__setattr__(self, "sun_direction", sun)
        if problems:
            raise SceneValidationError(problems, "lighting")


# --------------------------------------------------------------------------- Scene


@dataclass(frozen=True, eq=False)
class Scene:
    """A simulation-ready 4D scene: objects, camera, ground and lighting over ``n_frames``.

    Parameters
    ----------
    instances : sequence of :class:`Instance` with unique labels, each with ``n_frames`` poses
    camera : :class:`Camera` with ``n_frames`` frames
    ground : :class:`Ground`
    lighting : :class:`Lighting`
    fps : frames per second of the source video (> 0)
    meta : JSON-like metadata (provenance, what each stage changed, fallbacks used)

    ``n_frames`` is taken from the camera.
    """

    instances: tuple[Instance, ...]
    camera: Camera
    ground: Ground = field(default_factory=Ground)
    lighting: Lighting = field(default_factory=Lighting)
    fps: float = 30.0
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        problems = self._problems()
        if problems:
            raise SceneValidationError(problems)

    def _problems(self) -> list[str]:
        problems: list[str] = []
        if isinstance(self.instances, Instance) or not isinstance(self.instances, Sequence):
            problems.append("scene.instances must be a sequence of Instance")
            return problems
        object.__setattr__(self, "instances", tuple(self.instances))
        if not isinstance(self.camera, Camera):
            problems.append(f"scene.camera must be an ovow.Camera, got {type(self.camera).__name__}")
            return problems
        T = self.camera.n_frames
        seen: set[str] = set()
        for i, inst in enumerate(self.instances):
            if not isinstance(inst, Instance):
                problems.append(f"scene.instances[{i}] must be an ovow.Instance, got {type(inst).__name__}")
                continue
            if inst.label in seen:
                problems.append(f"instance {inst.label!r}: label used twice; labels must be unique")
            seen.add(inst.label)
            if inst.n_frames != T:
                problems.append(f"instance {inst.label!r}.poses has {inst.n_frames} frames, the camera has {T}")
        for attr, kind in (("ground", Ground), ("lighting", Lighting)):
            if not isinstance(getattr(self, attr), kind):
                problems.append(f"scene.{attr} must be an ovow.{kind.__name__}")
        try:
            fps = float(self.fps)
            if not np.isfinite(fps) or fps <= 0:
                problems.append(f"scene.fps must be > 0, got {self.fps}")
            object.__setattr__(self, "fps", fps)
        except (TypeError, ValueError):
            problems.append(f"scene.fps must be a number, got {self.fps!r}")
        try:
            object.__setattr__(self, "meta", _freeze(self.meta or {}))
        except TypeError as exc:
            problems.append(f"scene.meta: {exc}")
        return problems

    # -- validation beyond construction
    def validate(self) -> list[str]:
        """Every problem that makes this scene not simulation-ready, each naming instance and field.

        Construction already rejects malformed data; this adds what is legal but
        not usable in a simulator (open meshes, inverted or degenerate volumes).
        Returns an empty list for a good scene.
        """
        problems = []
        for inst in self.instances:
            name = f"instance {inst.label!r}.mesh"
            if not inst.mesh.watertight:
                problems.append(f"{name} is not watertight (open or non-manifold edges)")
            vol = inst.mesh.volume
            if vol <= 0:
                problems.append(f"{name} has volume {vol:.3e} m^3: faces inverted or mesh degenerate")
            extent = np.ptp(inst.mesh.vertices, axis=0)
            if extent.min() < 1e-4:
                problems.append(f"{name} is flat ({extent.min() * 1000:.2f} mm thick); a solid needs thickness")
        return problems

    # -- access
    @property
    def n_frames(self) -> int:
        return self.camera.n_frames

    @property
    def labels(self) -> list[str]:
        return [inst.label for inst in self.instances]

    def _index(self, which: int | str) -> int:
        if isinstance(which, str):
            for i, inst in enumerate(self.instances):
                if inst.label == which:
                    return i
            raise KeyError(f"no instance labelled {which!r}; labels are {self.labels}")
        if not -len(self.instances) <= which < len(self.instances):
            raise IndexError(f"instance index {which} out of range for {len(self.instances)} instances")
        return int(which)

    def instance(self, label: int | str) -> Instance:
        """The instance with this label (or index)."""
        return self.instances[self._index(label)]

    def world_vertices(self, which: int | str, t: int) -> np.ndarray:
        """(V, 3) world-frame vertices of instance ``which`` (index or label) at frame t."""
        return self.instance(which).world_vertices(t)

    def frame(self, t: int) -> Scene:
        """A one-frame scene holding frame ``t`` (negative indices count from the end)."""
        if not -self.n_frames <= t < self.n_frames:
            raise IndexError(f"frame {t} out of range for a {self.n_frames}-frame scene")
        sl = slice(t, t + 1) if t != -1 else slice(t, None)
        instances = [
            dataclasses.replace(
                inst,
                poses=inst.poses[sl],
                vertices=None if inst.vertices is None else inst.vertices[sl],
            )
            for inst in self.instances
        ]
        camera = dataclasses.replace(self.camera, K=self.camera.K[sl], world_to_camera=self.camera.world_to_camera[sl])
        meta = dict(self.meta)
        meta["source_frame"] = int(t % self.n_frames)
        return dataclasses.replace(self, instances=tuple(instances), camera=camera, meta=meta)

    def bounds(self, t: int | None = None) -> np.ndarray:
        """(2, 3) world AABB of all objects at frame t (all frames when None)."""
        frames = range(self.n_frames) if t is None else [t]
        if not self.instances:
            return np.zeros((2, 3))
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for inst in self.instances:
            for f in frames:
                v = inst.world_vertices(f)
                lo = np.minimum(lo, v.min(axis=0))
                hi = np.maximum(hi, v.max(axis=0))
        return np.stack([lo, hi])

    def instance_bounds(self, which: int | str, t: int) -> np.ndarray:
        """(2, 3) world AABB of one instance at frame t."""
        v = self.world_vertices(which, t)
        return np.stack([v.min(axis=0), v.max(axis=0)])

    @property
    def diagonal(self) -> float:
        """Length (m) of the diagonal of the world AABB of all objects over all frames.

        The paper's tolerances (eps, delta_max, tau_contact) are fractions of it.
        """
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))

    def replace(self, **changes) -> Scene:
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_instances(self, instances: Sequence[Instance]) -> Scene:
        return dataclasses.replace(self, instances=tuple(instances))

    def with_meta(self, **entries) -> Scene:
        """A copy whose metadata has ``entries`` added (or replaced)."""
        meta = thaw(self.meta)
        meta.update(entries)
        return dataclasses.replace(self, meta=meta)

    def save(self, path) -> None:
        """Write a scene bundle directory at ``path`` (atomically); see :mod:`ovow.io.bundle`."""
        from ovow.io.bundle import save_bundle

        save_bundle(self, path)

    def summary(self) -> str:
        """A human-readable multi-line summary (what ``ovow inspect`` prints)."""
        from ovow.io.inspect import describe_scene

        return describe_scene(self)


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms, exact for SE(3)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (deg) of rotations (..., 3, 3); a float for one rotation."""
    cos = (np.trace(np.asarray(R, dtype=np.float64), axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) transform from a rotation (3, 3) and translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T
