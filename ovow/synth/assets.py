"""The object library of synthetic scenes: watertight shapes with concavities and thin parts.

Every builder returns a watertight ``trimesh.Trimesh`` standing upright in its rest
orientation (the way it would lie on a table), in metres. :func:`library_asset` then
scales it to a size drawn from the shape's range (all within 4-40 cm), recentres it so
the object frame sits at the centre of its bounding box, and gives it a colour.
Booleans go through manifold3d (trimesh's ``manifold`` engine), so results are
watertight by construction.

User meshes (``--assets DIR``) are loaded by :func:`load_asset_dir` and go through the
same scaling and colouring.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovow.errors import InputError

#: named colours (sRGB, 0-255) used for object appearance and descriptions
COLORS: dict[str, tuple[int, int, int]] = {
    "red": (200, 40, 40),
    "green": (50, 160, 70),
    "blue": (40, 80, 200),
    "yellow": (230, 200, 40),
    "orange": (240, 130, 30),
    "purple": (130, 60, 170),
    "cyan": (40, 190, 200),
    "white": (235, 235, 230),
    "brown": (130, 80, 40),
    "pink": (240, 130, 170),
    "grey": (120, 120, 125),
    "black": (35, 35, 40),
}
#: mesh file suffixes read from a user asset folder
ASSET_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
#: circle resolution of revolved and round shapes (segments); enough for < 1 mm chord error at 40 cm
SECTIONS = 48


@dataclass(frozen=True)
class Asset:
    """One object ready to be placed.

    Parameters
    ----------
    noun : what the object is ("mug"); labels are ``<noun>_<index>``
    mesh : watertight ``trimesh.Trimesh``, object frame at the bounding-box centre, metres,
        upright (+Z up) in its rest orientation
    color : colour name (a key of :data:`COLORS`)
    flat_top : True when the top is a flat convex face another object can rest on
    """

    noun: str
    mesh: object
    color: str
    flat_top: bool = False

    @property
    def rgba(self) -> np.ndarray:
        """(4,) uint8 colour."""
        return np.array([*COLORS[self.color], 255], dtype=np.uint8)

    @property
    def description(self) -> str:
        return f"{self.color} {self.noun}"


# --------------------------------------------------------------------------- builders


def _revolve(profile) -> object:
    """Solid of revolution about +Z of a closed (radius, z) profile that starts and ends on the axis."""
    import trimesh

    mesh = trimesh.creation.revolve(np.asarray(profile, np.float64), sections=SECTIONS)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _union(*meshes):
    import trimesh

    return trimesh.boolean.union(list(meshes), engine="manifold")


def _difference(a, b):
    import trimesh

    return trimesh.boolean.difference([a, b], engine="manifold")


def _cup_profile(radius: float, height: float, wall: float, floor: float) -> list:
    """Profile of an open cup: outside up, rim, inside down to the floor, back to the axis."""
    return [(0, 0), (radius, 0), (radius, height), (radius - wall, height), (radius - wall, floor), (0, floor)]


def _mug(rng) -> object:
    import trimesh

    r, h = 0.04, rng.uniform(0.08, 0.11)
    cup = _revolve(_cup_profile(r, h, 0.005, 0.008))
    # handle: a torus in the XZ plane beside the wall, thin (the part meshes struggle with)
    handle = trimesh.creation.torus(0.025, 0.006, major_sections=SECTIONS, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([r + 0.008, 0, h / 2])
    cavity = trimesh.creation.cylinder(radius=r - 0.005, height=h, sections=SECTIONS)
    cavity.apply_translation([0, 0, h / 2 + 0.008])
    return _difference(_union(cup, handle), cavity)


def _bowl(rng) -> object:
    R, wall = 0.07, 0.005
    depth = rng.uniform(0.045, 0.06)
    angles = np.linspace(0.0, 1.0, 12)
    outer = [(R * np.sin(a * np.arccos(1 - depth / R)), R - R * np.cos(a * np.arccos(1 - depth / R))) for a in angles]
    inner = [(max(x - wall, 0.0), z + wall) for x, z in outer[::-1]]
    foot = [(0.0, 0.0), (0.03, 0.0), (0.03, 0.006)]
    profile = foot + [(x, z + 0.006) for x, z in outer[3:]] + [(x, z + 0.006) for x, z in inner[:-3]] + [(0.0, 0.006 + wall)]
    return _revolve(profile)


def _box(rng):
    import trimesh

    return trimesh.creation.box(rng.uniform([0.06, 0.05, 0.04], [0.14, 0.1, 0.1]))


def _book(rng):
    import trimesh

    return trimesh.creation.box([rng.uniform(0.15, 0.24), rng.uniform(0.1, 0.17), rng.uniform(0.015, 0.04)])


def _bottle(rng) -> object:
    r, h = rng.uniform(0.025, 0.04), rng.uniform(0.18, 0.28)
    neck = 0.012
    return _revolve([(0, 0), (r, 0), (r, 0.65 * h), (neck, 0.85 * h), (neck, h), (0, h)])


def _bracket(rng):
    """An L-bracket of 5 mm plate: one leg on the ground, one standing."""
    import trimesh

    t, w = 0.005, rng.uniform(0.03, 0.05)
    a, b = rng.uniform(0.06, 0.1), rng.uniform(0.05, 0.09)
    base = trimesh.creation.box([a, w, t])
    base.apply_translation([a / 2, 0, t / 2])
    leg = trimesh.creation.box([t, w, b])
    leg.apply_translation([t / 2, 0, b / 2])
    return _union(base, leg)


def _torus(rng):
    import trimesh

    major = rng.uniform(0.04, 0.07)
    return trimesh.creation.torus(major, rng.uniform(0.012, 0.02), major_sections=SECTIONS, minor_sections=20)


def _can(rng):
    import trimesh

    return trimesh.creation.cylinder(radius=rng.uniform(0.03, 0.045), height=rng.uniform(0.08, 0.14), sections=SECTIONS)


def _cone(rng):
    import trimesh

    return trimesh.creation.cone(radius=rng.uniform(0.03, 0.06), height=rng.uniform(0.07, 0.14), sections=SECTIONS)


def _vase(rng) -> object:
    h = rng.uniform(0.14, 0.22)
    z = np.linspace(0, h, 10)
    r = 0.035 + 0.02 * np.sin(np.pi * z / h * 1.3)
    outside = list(zip(r, z))
    inside = [(ri - 0.004, zi) for ri, zi in zip(r[::-1], z[::-1]) if zi > 0.01]
    return _revolve([(0, 0), *outside, *inside, (0, 0.01)])


def _tray(rng):
    import trimesh

    x, y, h = rng.uniform(0.16, 0.3), rng.uniform(0.12, 0.2), rng.uniform(0.025, 0.04)
    outer = trimesh.creation.box([x, y, h])
    inner = trimesh.creation.box([x - 0.012, y - 0.012, h])
    inner.apply_translation([0, 0, 0.006])
    return _difference(outer, inner)


def _dumbbell(rng):
    """Two discs joined by a thin bar, lying on the discs' rims."""
    import trimesh

    r, L = rng.uniform(0.025, 0.04), rng.uniform(0.12, 0.2)
    rot = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    parts = []
    for x in (-L / 2, L / 2):
        disc = trimesh.creation.cylinder(radius=r, height=0.02, sections=SECTIONS)
        disc.apply_transform(rot)
        disc.apply_translation([x, 0, 0])
        parts.append(disc)
    bar = trimesh.creation.cylinder(radius=0.008, height=L, sections=24)
    bar.apply_transform(rot)
    return _union(*parts, bar)


def _wedge(rng):
    """A door-stop wedge: a right triangle extruded along Y."""
    import trimesh

    x, y, h = rng.uniform(0.08, 0.15), rng.uniform(0.04, 0.08), rng.uniform(0.03, 0.06)
    points = [[0, 0, 0], [x, 0, 0], [0, 0, h], [0, y, 0], [x, y, 0], [0, y, h]]
    return trimesh.convex.convex_hull(np.array(points))


def _tube(rng):
    """An upright pipe section: a hollow through-hole cylinder."""
    import trimesh

    r, h = rng.uniform(0.03, 0.05), rng.uniform(0.06, 0.12)
    outer = trimesh.creation.cylinder(radius=r, height=h, sections=SECTIONS)
    inner = trimesh.creation.cylinder(radius=r - 0.005, height=h * 1.5, sections=SECTIONS)
    return _difference(outer, inner)


#: noun -> (builder, flat top usable as a support); 14 shapes, several concave or thin
SHAPES: dict[str, tuple[Callable, bool]] = {
    "mug": (_mug, False),
    "bowl": (_bowl, False),
    "box": (_box, True),
    "book": (_book, True),
    "bottle": (_bottle, False),
    "bracket": (_bracket, False),
    "torus": (_torus, False),
    "can": (_can, True),
    "cone": (_cone, False),
    "vase": (_vase, False),
    "tray": (_tray, False),
    "dumbbell": (_dumbbell, False),
    "wedge": (_wedge, False),
    "tube": (_tube, False),
}

#: allowed largest extent of any object, metres (4-40 cm)
SIZE_RANGE = (0.04, 0.40)


def _finish(noun: str, mesh, color: str, flat_top: bool) -> Asset:
    """Recentre at the bounding-box centre and check the mesh is a usable solid."""
    mesh = mesh.copy()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    if not mesh.is_watertight or mesh.volume <= 0:
        raise InputError(
            f"asset {noun!r} is not a closed solid (watertight {mesh.is_watertight}, volume {mesh.volume:.2e} m^3); "
            "repair the mesh (e.g. trimesh.repair.fill_holes or a remesher) before using it"
        )
    return Asset(noun, mesh, color, flat_top)


def library_asset(noun: str, rng: np.random.Generator, color: str | None = None) -> Asset:
    """A fresh random instance of library shape ``noun`` (dimensions drawn from ``rng``)."""
    if noun not in SHAPES:
        raise InputError(f"unknown shape {noun!r}; the library has {sorted(SHAPES)}")
    build, flat_top = SHAPES[noun]
    mesh = build(rng)
    color = color or str(rng.choice(sorted(COLORS)))
    return _finish(noun, mesh, color, flat_top)


def _noun_from_name(stem: str) -> str:
    noun = re.sub(r"[^a-z0-9]+", "_", stem.lower()).strip("_")
    noun = re.sub(r"_?\d+$", "", noun) or "object"
    return noun


def load_asset_dir(path: str | Path) -> list[tuple[str, object]]:
    """Meshes of a user folder as ``(noun, trimesh.Trimesh)``, sorted by file name.

    Each mesh must be watertight; its noun comes from the file name ("Red Mug 2.obj" ->
    "red_mug"). Units are not trusted: :func:`user_asset` rescales every mesh.
    """
    import trimesh

    folder = Path(path)
    if not folder.is_dir():
        raise InputError(f"asset folder {folder} does not exist; give a folder of {', '.join(ASSET_SUFFIXES)} files")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in ASSET_SUFFIXES)
    if not files:
        raise InputError(f"asset folder {folder} holds no mesh files ({', '.join(ASSET_SUFFIXES)})")
    out, bad = [], []
    for file in files:
        try:
            mesh = trimesh.load(file, force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types for unreadable files
            bad.append(f"{file.name}: cannot be read ({exc})")
            continue
        if not mesh.is_watertight or len(mesh.faces) == 0:
            bad.append(f"{file.name}: not watertight")
            continue
        if mesh.volume < 0:
            mesh.invert()
        out.append((_noun_from_name(file.stem), mesh))
    if bad:
        raise InputError(
            f"asset folder {folder} has meshes that cannot be simulated: {'; '.join(bad)}. "
            "Repair them (closed, manifold) or remove them from the folder"
        )
    return out


def user_asset(noun: str, mesh, rng: np.random.Generator, color: str | None = None) -> Asset:
    """A user mesh scaled so its largest extent is drawn from 8-25 cm (inside :data:`SIZE_RANGE`)."""
    mesh = mesh.copy()
    mesh.apply_scale(rng.uniform(0.08, 0.25) / float(np.ptp(mesh.bounds, axis=0).max()))
    color = color or str(rng.choice(sorted(COLORS)))
    return _finish(noun, mesh, color, flat_top=False)
