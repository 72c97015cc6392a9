"""Compose a synthetic scene with exact ground truth: objects, layout, settling, motion, camera.

The steps follow the paper's benchmark pipeline (appendix A): sample 3-5 assets, place
them on the ground without overlap, let MuJoCo settle them under gravity, animate the
movers (kinematic rigid paths, or a soft flex simulated with its pusher), and put a
camera looking down at them. Every random choice draws from one generator seeded by
``config.seed``, and MuJoCo is deterministic, so a seed gives the same scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ovow.errors import InputError, SimulationError
from ovow.progress import stage
from ovow.scene import Ground, Instance, Lighting, Mesh, Motion, Scene
from ovow.synth import assets as lib
from ovow.synth.camera import occluding_azimuth, orbit
from ovow.synth.config import DEFORMABLES, SynthConfig, draw
from ovow.synth.layout import footprint, place
from ovow.synth.sim import HullDistance, settle
from ovow.synth.trajectories import plan_movers

#: lighting the renderer uses (and the ground truth records): soft ambient plus a key light
LIGHTING = Lighting(ambient=np.array([0.35, 0.35, 0.35]), sun_direction=np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82]))


def _draw_assets(n: int, config: SynthConfig, rng: np.random.Generator, colours: list[str]) -> list[lib.Asset]:
    """``n`` assets: distinct library shapes where possible (or user meshes), distinct colours where possible."""
    if config.assets is not None:
        pool = lib.load_asset_dir(config.assets)
        picks = rng.permutation(len(pool))[:n] if n <= len(pool) else rng.integers(0, len(pool), n)
        return [lib.user_asset(*pool[int(k)], rng, colours[i % len(colours)]) for i, k in enumerate(picks)]
    nouns = list(rng.permutation(sorted(lib.SHAPES)))[:n]
    if config.layout == "stacked" and n >= 2 and not any(lib.SHAPES[x][1] for x in nouns):
        nouns[0] = str(rng.choice(["book", "box"]))  # a stack needs a flat top to rest on
    return [lib.library_asset(str(noun), rng, colours[i % len(colours)]) for i, noun in enumerate(nouns)]


def _instance(index: int, noun: str, mesh, rgba, poses, motion: Motion, config: SynthConfig, description: str) -> Instance:
    colors = np.tile(rgba, (len(mesh.vertices), 1))
    return Instance(
        f"{noun}_{index}", motion, Mesh(mesh.vertices, mesh.faces, vertex_colors=colors), poses,
        density=config.density, friction=config.friction, description=description,
    )


def compose(config: SynthConfig) -> Scene:
    """The ground-truth :class:`Scene` of ``config``: all frames, objects settled, camera set.

    Labels are ``<noun>_<index>`` with the instance's index in the scene (``mug_0``,
    ``bowl_1``); descriptions name the colour ("red mug"). ``scene.meta`` records the
    layout, trajectories, supports and settling residuals.
    """
    rng = np.random.default_rng(config.seed)
    T = config.n_frames
    n = draw(config.n_objects, rng)
    colours = [str(c) for c in rng.permutation(sorted(lib.COLORS))]
    setup = None
    if config.motion == "deformable":
        from ovow.synth.deform import N_PARTS, build_setup

        fits = [k for k in DEFORMABLES if 1 + N_PARTS[k] <= n]
        kind = config.deformable or str(rng.choice(fits))
        if 1 + N_PARTS[kind] > n:
            raise InputError(
                f"the {kind} set-up has {1 + N_PARTS[kind]} objects (the soft {kind} and what deforms it) but the scene "
                f"may hold {n}; ask for more objects (--objects {1 + N_PARTS[kind]}-5) or another deformable"
            )
        setup = build_setup(kind, rng, T, config.fps)
    n_library = n - (0 if setup is None else 1 + len(setup.parts))
    with stage("synth: compose and settle"):
        assets = _draw_assets(n_library, config, rng, colours) if n_library else []
        reserved = None if setup is None else (0.0, 0.0, setup.radius)
        layout = place(assets, config.layout, rng, touch_gap=config.touch_gap, margin=config.spread_margin, reserved=reserved) if assets else None
        assets = layout.assets if layout else []
        if assets:
            rest, settle_report = settle([a.mesh for a in assets], layout.poses, seconds=config.settle_seconds,
                                         timestep=config.timestep, density=config.density, friction=config.friction)
        else:
            rest, settle_report = [], {}
    tracks = {i: np.repeat(p[None], T, axis=0) for i, p in enumerate(rest)}
    motions = {i: Motion.STATIC for i in range(len(assets))}
    meta: dict = {"trajectories": {}, "support": {}}
    if config.motion == "rigid":
        tracks, motions = _animate(assets, rest, layout.support, tracks, motions, config, rng, meta)
    instances = [
        _instance(i, a.noun, a.mesh, a.rgba, tracks[i], motions[i], config, a.description) for i, a in enumerate(assets)
    ]
    meta["trajectories"] = {instances[i].label: kind for i, kind in meta["trajectories"].items()}
    if layout:
        meta["support"] = {instances[top].label: instances[base].label for top, base in layout.support.items()}
    if setup is not None:
        instances += _deformable(setup, instances, config, colours, meta)
    scene_points, positions, heights, radii = _extent(instances)
    # soft set-ups deform along X: look from the -Y side so the squash, bend or push is in view
    azimuth = occluding_azimuth(positions, heights, radii, config.elevation, rng) if setup is None else -np.pi / 2 + rng.uniform(-0.4, 0.4)
    camera = orbit(
        scene_points, n_frames=T, size=config.size, fov=config.fov, elevation=config.elevation, azimuth=azimuth,
        arc_degrees=config.arc_degrees if config.camera == "arc" else 0.0, distance=config.distance,
    )
    meta.update({
        "source": "ovow.synth", "seed": config.seed, "motion": config.motion, "layout": config.layout,
        "camera": config.camera, "settle": settle_report, "config": dataclasses.asdict(config),
    })
    return Scene(tuple(instances), camera, Ground(), LIGHTING, fps=config.fps, meta=meta)


def _animate(assets, rest, support, tracks, motions, config: SynthConfig, rng, meta):
    """Pick 1-2 movers off any stack and give each a collision-free kinematic path."""
    stacked = set(support) | set(support.values())
    candidates = [i for i in range(len(assets)) if i not in stacked]
    if not candidates:
        raise SimulationError("a rigid scene needs an object that is not part of a stack; use more objects")
    k = min(draw(config.n_movers, rng), len(candidates))
    kinds = [str(rng.choice(list(config.trajectories))) for _ in range(k)]
    xy = np.array([p[:2, 3] for p in rest])
    centre = xy.mean(axis=0)
    radius = float(max(np.hypot(*(xy[i] - centre)) + footprint(assets[i]) for i in range(len(assets)))) + 0.15
    # random order, but objects on the edge of the group first: they have room to move
    order = rng.permutation(candidates)
    order = sorted((int(i) for i in order), key=lambda i: -round(float(np.hypot(*(xy[i] - centre))), 2))
    hulls = HullDistance([a.mesh for a in assets])
    paths = plan_movers(rest, order, kinds, hulls, n_frames=config.n_frames, fps=config.fps, rng=rng, centre=centre, radius=radius)
    for (i, poses), kind in zip(paths.items(), kinds):
        tracks[i] = poses
        motions[i] = Motion.RIGID
        meta["trajectories"][i] = kind
    return tracks, motions


def _deformable(setup, statics: list[Instance], config: SynthConfig, colours: list[str], meta: dict) -> list[Instance]:
    """Simulate the soft set-up among the settled static objects; its instances (soft first, then parts)."""
    import trimesh

    from ovow.synth.deform import simulate, soft_instance

    fixed = [(trimesh.Trimesh(s.mesh.vertices, s.mesh.faces, process=False), s.poses[0]) for s in statics]
    with stage(f"synth: simulate soft {setup.kind}"):
        surface, faces, report = simulate(setup, fixed, n_frames=config.n_frames, fps=config.fps, timestep=config.timestep,
                                          friction=config.friction, density=config.density)
    index = len(statics)
    colour = colours[index % len(colours)]
    soft = soft_instance(f"{setup.kind}_{index}", surface, faces, np.array([*lib.COLORS[colour], 255], np.uint8),
                         mass=setup.mass, friction=config.friction, description=f"soft {colour} {setup.kind}")
    out = [soft]
    for part in setup.parts:
        index += 1
        colour = colours[index % len(colours)]
        motion = Motion.RIGID if part.moving else Motion.STATIC
        out.append(_instance(index, part.noun, part.mesh, np.array([*lib.COLORS[colour], 255], np.uint8), part.poses, motion,
                             config, f"{colour} {part.noun}"))
    meta["deformable"] = {"kind": setup.kind, "label": soft.label, **report}
    return out


def _extent(instances: list[Instance]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points of all objects over all frames (subsampled); ground positions (N, 2), heights and radii (N,) at frame 0."""
    points, positions, heights, radii = [], [], [], []
    for inst in instances:
        frames = range(0, inst.n_frames, max(1, inst.n_frames // 12))
        world = np.concatenate([inst.world_vertices(t) for t in frames])
        points.append(world)
        positions.append(inst.poses[0][:2, 3])
        first = inst.world_vertices(0)
        heights.append(float(first[:, 2].max()))
        radii.append(float(np.linalg.norm(first[:, :2] - inst.poses[0][:2, 3], axis=1).max()))
    if not points:
        raise SimulationError("the scene has no objects; ask for at least one")
    return np.concatenate(points), np.array(positions), np.array(heights), np.array(radii)
