"""Mass, centre of mass and full inertia tensor of an instance, shared by every exporter.

Computed from the watertight mesh (divergence theorem, via trimesh) and the instance's
density or mass. Exporters write these values explicitly, so no simulator derives
inertia from the visual mesh or from overlapping collision hulls (which would count
the overlap twice).

Guards against the known MuJoCo failures "mesh volume is too small" and "inertia
must satisfy A + B >= C / eigenvalue is too small" for thin or tiny meshes: a mesh
that is not watertight uses its convex hull, one with (almost) no volume uses its
oriented bounding box thickened to :attr:`InertiaConfig.min_thickness`, and every
principal moment is raised to at least that of a sphere of radius
``min_thickness / 2`` of the same mass (and all of them by that much when the
body is so flat that ``A + B >= C`` holds only to rounding).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from ovow.errors import ExportError
from ovow.scene import Instance, Mesh


@dataclass(frozen=True)
class InertiaConfig:
    """Guards for degenerate meshes (not paper parameters: simulator robustness)."""

    #: m^3; a mesh below this volume (1 mm^3) is treated as flat or tiny and boxed
    min_volume: float = 1e-9
    #: m; thickness given to flat meshes, and the floor on the radius of gyration x 2
    min_thickness: float = 2e-3


@dataclass(frozen=True, eq=False)
class MassProperties:
    """Rigid-body mass properties in the object frame.

    Attributes
    ----------
    mass : kg
    com : (3,) float64, centre of mass, object frame, metres
    inertia : (3, 3) float64, kg m^2, about the centre of mass, object-frame axes, symmetric positive definite
    volume : m^3, the volume the mass was spread over
    method : "mesh" (watertight mesh), "convex_hull" (mesh not watertight) or "box"
        (flat or tiny mesh), with "+min_inertia" when principal moments were raised
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    volume: float
    method: str = "mesh"
    principal: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        for name in ("com", "inertia"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        principal = np.linalg.eigvalsh(self.inertia)
        principal.setflags(write=False)
        object.__setattr__(self, "principal", principal)


def _box_props(mesh: Mesh, min_thickness: float):
    """Volume, centroid, unit-density inertia of the mesh's oriented bounding box, thickened."""
    import trimesh

    obb = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).bounding_box_oriented
    extents = np.maximum(np.asarray(obb.primitive.extents, dtype=np.float64), min_thickness)
    transform = np.asarray(obb.primitive.transform, dtype=np.float64)
    volume = float(np.prod(extents))
    a2, b2, c2 = extents**2
    local = volume / 12.0 * np.diag([b2 + c2, a2 + c2, a2 + b2])
    R = transform[:3, :3]
    return volume, transform[:3, 3].copy(), R @ local @ R.T


#: results per (immutable) instance, so the three exporters of one scene compute them once
_RESULTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def mass_properties(instance: Instance, *, config: InertiaConfig | None = None) -> MassProperties:
    """Mass properties of ``instance`` from its mesh (the template mesh for deformables).

    Uses ``instance.mass`` when given, else ``instance.density`` times the volume.
    Raises :class:`ExportError` when the mesh has no extent at all (a point or a line).
    """
    config = config or InertiaConfig()
    per_config = _RESULTS.setdefault(instance, {})
    if config not in per_config:
        per_config[config] = _compute(instance, config)
    return per_config[config]


def _compute(instance: Instance, config: InertiaConfig) -> MassProperties:
    import trimesh

    mesh = instance.mesh
    extent = np.ptp(mesh.vertices, axis=0)
    if np.sort(extent)[1] <= 0:
        raise ExportError(
            f"instance {instance.label!r}: its mesh spans {extent.tolist()} m, a point or a line has no "
            "mass properties; give it a solid mesh (at least a triangle with thickness)"
        )
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    method = "mesh"
    if not mesh.watertight or mesh.volume <= 0:
        # an open or inverted mesh has no meaningful enclosed volume; its hull does
        method = "convex_hull"
        try:
            tm = tm.convex_hull
        except Exception:  # qhull rejects flat input; the box guard below handles it
            tm = None
    volume = 0.0 if tm is None else float(tm.volume)
    if volume >= config.min_volume:
        com = np.asarray(tm.center_mass, dtype=np.float64)
        unit_inertia = np.asarray(tm.moment_inertia, dtype=np.float64) / float(tm.density)
    else:
        method = "box"
        volume, com, unit_inertia = _box_props(mesh, config.min_thickness)
    mass = float(instance.mass) if instance.mass is not None else float(instance.density) * volume
    inertia = unit_inertia * (mass / volume)
    inertia = 0.5 * (inertia + inertia.T)
    # a sphere of diameter min_thickness bounds how thin a simulated body may be
    floor = 0.4 * mass * (0.5 * config.min_thickness) ** 2
    evals, evecs = np.linalg.eigh(inertia)
    # flat bodies sit on the edge of MuJoCo's A + B >= C test; lifting every moment by the
    # floor moves them off it (a no-op in relative terms for any body thicker than the floor)
    margin = evals[0] + evals[1] - evals[2]
    if evals.min() < floor or margin < 1e-6 * evals[2]:
        method += "+min_inertia"
        evals = np.maximum(evals, floor) + floor
        inertia = evecs @ np.diag(evals) @ evecs.T
        inertia = 0.5 * (inertia + inertia.T)
    return MassProperties(mass=mass, com=com, inertia=inertia, volume=volume, method=method)
