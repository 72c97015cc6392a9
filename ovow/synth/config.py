"""Settings of a synthetic scene: one dataclass, every field documented and overridable."""

from __future__ import annotations

from dataclasses import dataclass

from ovow.errors import InputError

MOTIONS = ("static", "rigid", "deformable")
LAYOUTS = ("spread", "touching", "stacked", "clutter")
CAMERAS = ("static", "arc")
TRAJECTORIES = ("linear", "circular", "random-walk")
DEFORMABLES = ("ball", "slab", "sponge")


@dataclass(frozen=True)
class SynthConfig:
    """What to compose and how to film it. Defaults follow the paper's benchmark (appendix A).

    A range ``(lo, hi)`` is drawn from (inclusive) with the scene's seeded generator.
    """

    seed: int = 0
    """seeds the one generator every random choice draws from (same seed, same files)"""
    motion: str = "static"
    """static | rigid (1-2 kinematic movers) | deformable (a soft MuJoCo flex plus its pusher)"""
    n_frames: int = 108
    """frames recorded (paper: 108-frame videos)"""
    size: int = 512
    """image width and height in pixels (paper: 512 x 512)"""
    n_objects: int | tuple[int, int] = (3, 5)
    """objects per scene (paper: 3-5); in deformable scenes the soft object and its pusher count"""
    layout: str = "spread"
    """spread (apart) | touching (side by side, 0-5 mm gaps) | stacked (one on a flat top) | clutter"""
    assets: str | None = None
    """folder of watertight user meshes to draw objects from instead of the built-in library"""
    camera: str = "static"
    """static | arc (orbits the scene by ``arc_degrees`` over the sequence)"""
    fov: float = 45.0
    """vertical field of view, degrees"""
    distance: float | None = None
    """camera distance to the scene centre, metres; None frames the whole scene"""
    elevation: float = 35.0
    """camera elevation above the ground, degrees (looking down at the objects)"""
    arc_degrees: float = 60.0
    """azimuth swept by an ``arc`` camera over the sequence, degrees"""
    fps: float = 30.0
    """frames per second of the video and of the simulation clock"""
    n_movers: int | tuple[int, int] = (1, 2)
    """rigid movers in ``rigid`` scenes"""
    trajectories: tuple[str, ...] = TRAJECTORIES
    """trajectory kinds a rigid mover draws from (paper: linear, circular, random walk)"""
    deformable: str | None = None
    """soft object of ``deformable`` scenes: ball (squashed), slab (bends over a block), sponge (pushed); None draws one"""
    touch_gap: tuple[float, float] = (0.0, 0.005)
    """hull-to-hull gap range of ``touching`` layouts, metres"""
    spread_margin: float = 0.03
    """minimum clearance between footprints in ``spread`` layouts, metres"""
    settle_seconds: float = 1.0
    """simulated time for objects to settle under gravity before recording"""
    timestep: float = 0.002
    """MuJoCo timestep for settling and soft-body simulation, seconds"""
    density: float = 500.0
    """object density, kg/m^3"""
    friction: float = 0.8
    """sliding friction of objects and ground"""
    shadows: bool = False
    """render shadow maps (slower; off: no cast shadows)"""
    multisample: bool = False
    """anti-alias RGB (slower; off: jagged silhouettes; depth and masks are never blended)"""
    textures: bool = True
    """draw a procedural checker-and-speckle pattern in each rigid object's colour, so RGB shows its rotation"""

    def __post_init__(self):
        problems = []
        for name, value, allowed in (
            ("motion", self.motion, MOTIONS),
            ("layout", self.layout, LAYOUTS),
            ("camera", self.camera, CAMERAS),
        ):
            if value not in allowed:
                problems.append(f"{name} must be one of {'|'.join(allowed)}, got {value!r}")
        if self.deformable is not None and self.deformable not in DEFORMABLES:
            problems.append(f"deformable must be one of {'|'.join(DEFORMABLES)} or None, got {self.deformable!r}")
        bad = [t for t in self.trajectories if t not in TRAJECTORIES]
        if bad or not self.trajectories:
            problems.append(f"trajectories must be drawn from {'|'.join(TRAJECTORIES)}, got {self.trajectories!r}")
        lo, hi = _range(self.n_objects)
        if not 1 <= lo <= hi <= 12:
            problems.append(f"n_objects must be between 1 and 12 (a number or a range lo-hi), got {self.n_objects!r}")
        if self.motion == "deformable" and lo < 2:
            problems.append("a deformable scene needs n_objects >= 2 (the soft object and what deforms it)")
        mlo, mhi = _range(self.n_movers)
        if self.motion == "rigid" and not 1 <= mlo <= mhi:
            problems.append(f"n_movers must be >= 1 in a rigid scene, got {self.n_movers!r}")
        if self.motion == "rigid" and mlo > lo:
            problems.append(f"n_movers ({self.n_movers!r}) cannot exceed n_objects ({self.n_objects!r})")
        if self.n_frames < 1:
            problems.append(f"n_frames must be >= 1, got {self.n_frames}")
        if not 16 <= self.size <= 4096:
            problems.append(f"size must be 16-4096 pixels, got {self.size}")
        if not 5.0 <= self.fov <= 150.0:
            problems.append(f"fov must be 5-150 degrees, got {self.fov}")
        if not 5.0 <= self.elevation <= 89.0:
            problems.append(f"elevation must be 5-89 degrees (looking down at the objects), got {self.elevation}")
        if self.distance is not None and self.distance <= 0:
            problems.append(f"distance must be > 0 metres, got {self.distance}")
        if self.fps <= 0 or self.timestep <= 0 or self.settle_seconds < 0:
            problems.append("fps and timestep must be > 0 and settle_seconds >= 0")
        if self.layout == "stacked" and lo < 2:
            problems.append("a stacked layout needs n_objects >= 2")
        if problems:
            raise InputError("invalid synthetic scene settings: " + "; ".join(problems))


def _range(value) -> tuple[int, int]:
    if isinstance(value, (tuple, list)):
        return int(value[0]), int(value[1])
    return int(value), int(value)


def draw(value, rng) -> int:
    """An integer from a number or an inclusive range, drawn with ``rng``."""
    lo, hi = _range(value)
    return int(rng.integers(lo, hi + 1))


def parse_range(text: str) -> int | tuple[int, int]:
    """``"4"`` -> 4, ``"3-5"`` -> (3, 5) (for the command line)."""
    try:
        if "-" in text:
            lo, hi = (int(x) for x in text.split("-", 1))
            return (lo, hi)
        return int(text)
    except ValueError as exc:
        raise InputError(f"expected a number or a range like 3-5, got {text!r}") from exc
