"""Soft objects simulated as MuJoCo flexes: a squashed ball, a slab on a block bent by a lifter, a pushed sponge.

The soft body is a volumetric flex (dim 3, tetrahedra) with ``dof="trilinear"``: its
vertices follow a coarse interpolation grid, ~60x faster than one body per vertex (see
PLATFORM.md) and smooth enough for squashing, bending and pushing. What deforms it is
rigid and part of the ground truth: a kinematic plate or pusher (``rigid``), a fixed
block or wall (``static``).

The ground truth of the soft object is its tracked *surface*: the boundary triangles of
the tetrahedra, extracted once (one topology), with the flex vertex positions of every
frame (paper eq. 11: ``poses`` hold the centroid translation, ``vertices`` the rest).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ovow.errors import SimulationError
from ovow.scene import Instance, Mesh, Motion, edges_watertight, make_pose
from ovow.synth.sim import SOLREF, _mujoco, add_ground, add_mesh_body, compile_spec

#: soft material: Young's modulus (Pa) and Poisson ratio, a foam-like solid
YOUNG = {"ball": 3e4, "slab": 3e4, "sponge": 2e4}
POISSON = 0.3
#: simulated time (s) the soft object rests before recording starts, so frame 0 is at rest
PRE_ROLL = 0.3
#: the slab drops onto its block and its ends swing before they settle: a longer rest
SLAB_PRE_ROLL = 1.5
#: height (m) of the bar that lifts the slab's end; lower than the settled end so they do not touch at frame 0
LIFTER_HEIGHT = 0.015
#: m/s: the lifter's mean speed at most (a faster lift throws the slab's end up instead of bending it)
LIFTER_SPEED = 0.2
#: gap (m) between the ball's top (before it settles) and the squashing bar at frame 0. The bar is kinematic,
#: so from frame 0 ``ovow verify`` drops it onto the ball (2-3 cm): not at rest. Closer is worse for what is
#: measured (suite seed 3): a bar 6 mm above hides the top from the template (Chamfer 0.23 vs 0.14 cm^2) and the
#: reconstructed bar tips over on the ball in verify (52 deg); 1 mm: Chamfer 0.88 cm^2, the bar rolls off
PLATE_GAP = 0.02
#: rigid parts each set-up adds to the scene (ball: plate; slab: block and lifter; sponge: wall and pusher)
N_PARTS = {"ball": 1, "slab": 2, "sponge": 2}


@dataclass
class Part:
    """A rigid part of the set-up: ``mesh`` (trimesh, object frame), ``poses`` (T, 4, 4) world."""

    noun: str
    mesh: object
    poses: np.ndarray
    moving: bool


@dataclass
class Setup:
    """A deformable set-up centred at the origin, before simulation."""

    kind: str
    flexcomp: str  # the <flexcomp> element (MJCF), at its world position
    mass: float
    parts: list[Part] = field(default_factory=list)
    radius: float = 0.0  # ground footprint radius (m) that other objects keep clear of
    pre_roll: float = PRE_ROLL


def _ease(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _flexcomp(kind: str, body: str, pos) -> str:
    return (
        f'<flexcomp name="soft" dim="3" dof="trilinear" pos="{pos[0]} {pos[1]} {pos[2]}" radius="0.001" {body}>'
        f'<contact condim="3" solref="{SOLREF[0]} {SOLREF[1]}" solimp=".95 .99 .0001" selfcollide="none"/>'
        f'<edge equality="false"/><elasticity young="{YOUNG[kind]}" poisson="{POISSON}" damping="0.002"/>'
        "</flexcomp>"
    )


def _box(extents):
    import trimesh

    return trimesh.creation.box(extents)


def _track(n_frames: int, start, end, u0: float, u1: float, back: float | None = None) -> np.ndarray:
    """(T, 3) positions easing from ``start`` to ``end`` over [u0, u1] of the clip (and back from ``back``)."""
    u = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    s = _ease((u - u0) / (u1 - u0))
    if back is not None:
        s = s - _ease((u - back) / (1.0 - back) * 1.25)
    return np.asarray(start) + s[:, None] * (np.asarray(end) - np.asarray(start))


def _poses(track: np.ndarray) -> np.ndarray:
    return np.stack([make_pose(t=p) for p in track])


def build_setup(kind: str, rng: np.random.Generator, n_frames: int, fps: float) -> Setup:
    """Geometry and kinematics of one deformable set-up (``ball`` | ``slab`` | ``sponge``)."""
    import trimesh
    from scipy.spatial import Delaunay

    if kind == "ball":
        # a ball squashed to ~60 % of its height by a plate that comes down and lifts again
        r = rng.uniform(0.04, 0.06)
        points = np.concatenate([
            trimesh.creation.icosphere(subdivisions=3, radius=r).vertices,
            trimesh.creation.icosphere(subdivisions=1, radius=0.5 * r).vertices,
            np.zeros((1, 3)),
        ])
        tets = Delaunay(points).simplices
        body = (f'type="direct" cellcount="2 2 2" mass="{0.3 * r / 0.05:.4f}" point="{" ".join(f"{x:.6f}" for x in points.ravel())}" '
                f'element="{" ".join(map(str, tets.ravel()))}"')
        # a bar along X, narrow in Y: the camera looks from -Y (compose.py), so the ball's
        # sides stay in view under it (a square plate 3r wide hid the ball at 35 deg elevation)
        half = np.array([1.5 * r, 0.35 * r, 0.008])
        # the bar starts above the ball's top (PLATE_GAP), comes down and goes back
        top = 2 * r + 0.002
        track = _track(n_frames, [0, 0, top + PLATE_GAP + half[2]], [0, 0, 0.6 * 2 * r + half[2]], 0.15, 0.55, back=0.7)
        plate = Part("plate", _box(2 * half), _poses(track), moving=True)
        return Setup(kind, _flexcomp(kind, body, (0, 0, r + 0.002)), 0.3 * r / 0.05, [plate], radius=1.6 * r)
    if kind == "slab":
        # a soft bar settled across a narrow block (its ends sag), then bent: a bar lying on the
        # ground under one end rises, lifts that end above level and lowers again. Every part is at
        # rest at frame 0 (the lifter lies on the ground, the slab has settled), so the first frame
        # is a physically valid start (``ovow verify``)
        length, width, thick = rng.uniform(0.22, 0.3), rng.uniform(0.05, 0.07), 0.02
        block = np.array([0.05, width + 0.04, rng.uniform(0.05, 0.07)])
        count = (14, 4, 3)
        spacing = (length / (count[0] - 1), width / (count[1] - 1), thick / (count[2] - 1))
        body = (f'type="grid" cellcount="4 1 1" mass="0.15" count="{count[0]} {count[1]} {count[2]}" '
                f'spacing="{spacing[0]:.6f} {spacing[1]:.6f} {spacing[2]:.6f}"')
        support = Part("block", _box(block), _poses(np.tile([0, 0, block[2] / 2], (n_frames, 1))), moving=False)
        lifter_size = np.array([0.02, width + 0.04, LIFTER_HEIGHT])
        x = 0.5 * length - 0.025  # under the end, inside it so the lifted end cannot slip off
        # the lifter's top rises from the ground to just above the block's top: the end bends up past level,
        # no faster than LIFTER_SPEED (a short clip lifts less: 16 frames at full height, 0.27 m/s, flung the slab 20 cm up)
        u0, u1 = 0.1, 0.45  # the share of the clip the lift takes
        rise = min(block[2] + 0.01 - LIFTER_HEIGHT, LIFTER_SPEED * (u1 - u0) * n_frames / fps)
        track = _track(n_frames, [x, 0, LIFTER_HEIGHT / 2], [x, 0, LIFTER_HEIGHT / 2 + rise], u0, u1, back=0.6)
        lifter = Part("lifter", _box(lifter_size), _poses(track), moving=True)
        pos = (0, 0, block[2] + thick / 2 + 0.003)
        return Setup(kind, _flexcomp(kind, body, pos), 0.15, [support, lifter], radius=0.55 * length, pre_roll=SLAB_PRE_ROLL)
    # a soft cube pushed by a sliding block against a fixed wall
    a = rng.uniform(0.07, 0.1)
    count, step = 6, a / 5
    body = f'type="grid" cellcount="1 1 1" mass="0.1" count="{count} {count} {count}" spacing="{step:.6f} {step:.6f} {step:.6f}"'
    wall_size = np.array([0.04, a + 0.04, a])
    pusher_size = np.array([0.04, a + 0.02, 0.7 * a])
    wall_x = a / 2 + 0.002 + wall_size[0] / 2
    start_x = -a / 2 - 0.005 - pusher_size[0] / 2
    track = _track(n_frames, [start_x, 0, pusher_size[2] / 2], [start_x + 0.4 * a, 0, pusher_size[2] / 2], 0.1, 0.75)
    wall = Part("wall", _box(wall_size), _poses(np.tile([wall_x, 0, wall_size[2] / 2], (n_frames, 1))), moving=False)
    pusher = Part("pusher", _box(pusher_size), _poses(track), moving=True)
    return Setup(kind, _flexcomp(kind, body, (0, 0, a / 2 + 0.002)), 0.1, [wall, pusher], radius=a / 2 + 0.09)


def boundary(tets: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface of a tetrahedral mesh: (used vertex ids (V,), faces (F, 3) into them, outward)."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    opposite = np.concatenate([tets[:, 0], tets[:, 1], tets[:, 2], tets[:, 3]])
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    outer = counts[inverse.ravel()] == 1
    faces, opposite = faces[outer], opposite[outer]
    p = points[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    inward = np.einsum("ij,ij->i", normal, points[opposite] - p[:, 0]) > 0
    faces[inward] = faces[inward][:, ::-1]
    used, compact = np.unique(faces, return_inverse=True)
    return used, compact.reshape(-1, 3)


def simulate(setup: Setup, statics: list[tuple[object, np.ndarray]], *, n_frames: int, fps: float, timestep: float,
             friction: float, density: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Run the set-up with ``statics`` ((trimesh, (4, 4) pose) pairs) fixed in place.

    Returns
    -------
    surface : (T, V, 3) world positions of the soft surface vertices per frame
    faces : (F, 3) outward triangles of the surface (one topology)
    report : dict (steps per frame, timestep)
    """
    mujoco = _mujoco()
    substeps = max(1, int(round(1.0 / (fps * timestep))))
    dt = 1.0 / (fps * substeps)  # frames fall exactly on simulation steps
    xml = (f'<mujoco><option timestep="{dt}" integrator="discrete" solver="Newton"/>'
           f"<worldbody>{setup.flexcomp}</worldbody></mujoco>")
    spec = mujoco.MjSpec.from_string(xml)
    add_ground(spec, friction)
    for k, (mesh, pose) in enumerate(statics):
        add_mesh_body(spec, f"static{k}", mesh, pose, kind="fixed", density=density, friction=friction)
    mocap = []
    for k, part in enumerate(setup.parts):
        add_mesh_body(spec, f"part{k}", part.mesh, part.poses[0], kind="mocap" if part.moving else "fixed",
                      density=density, friction=friction)
        if part.moving:
            mocap.append(part)
    model = compile_spec(spec, f"{setup.kind} soft-body model")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    start = model.flex_elemdataadr[0]
    tets = model.flex_elem[start:start + 4 * model.flex_elemnum[0]].reshape(-1, 4)
    used, faces = boundary(tets, data.flexvert_xpos.copy())
    if not edges_watertight(faces):
        raise SimulationError(f"the {setup.kind} flex surface is not closed; this is a bug in ovow.synth.deform")

    def hold(t: int) -> None:
        for k, part in enumerate(mocap):
            data.mocap_pos[k] = part.poses[t][:3, 3]

    hold(0)
    for _ in range(int(round(setup.pre_roll / dt))):
        mujoco.mj_step(model, data)
    surface = np.empty((n_frames, len(used), 3))
    for t in range(n_frames):
        if t:
            hold(t)
            for _ in range(substeps):
                mujoco.mj_step(model, data)
        # after mj_step the flex vertices lag the state by one step; recompute them
        mujoco.mj_kinematics(model, data)
        mujoco.mj_flex(model, data)
        surface[t] = data.flexvert_xpos[used]
    if data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number or not np.isfinite(surface).all():
        raise SimulationError(f"the {setup.kind} soft-body simulation diverged; try another seed")
    report = {"substeps": substeps, "timestep": dt, "soft_vertices": len(used), "soft_faces": len(faces),
              "young": YOUNG[setup.kind], "poisson": POISSON, "mass": setup.mass}
    return surface, faces, report


def soft_instance(label: str, surface: np.ndarray, faces: np.ndarray, rgba: np.ndarray, *, mass: float,
                  friction: float, description: str) -> Instance:
    """A deformable :class:`Instance` from world surface positions ``surface`` (T, V, 3)."""
    centroid = surface.mean(axis=1)
    local = surface - centroid[:, None]
    poses = np.stack([make_pose(t=c) for c in centroid])
    mesh = Mesh(local[0], faces, vertex_colors=np.tile(rgba, (local.shape[1], 1)))
    return Instance(label, Motion.DEFORMABLE, mesh, poses, vertices=local, mass=mass, friction=friction,
                    description=description)
