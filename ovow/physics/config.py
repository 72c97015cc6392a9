"""Defaults of stage 4 (assembly) and of the MuJoCo verification, in one place each.

Every length tolerance of the assembly is a fraction of the scene diagonal (the AABB
diagonal of all objects over all frames, :attr:`ovow.Scene.diagonal`), as in the paper
(section 3.4). Every field is overridable: ``assemble(scene, eps=0.004)``,
``AssemblyConfig(n_asm=5)``, or ``ovow assemble --eps 0.004`` on the command line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ovow.errors import OvowError


@dataclass(frozen=True)
class AssemblyConfig:
    """Physics-grounded assembly (paper section 3.4, eq. 10-13)."""

    n_plane: int = 5
    """N_plane: ground candidates extracted by iterative RANSAC (paper: 5)."""
    p_contact: float = 0.03
    """p: contact proximity is the median of the bottom p of |distance| (paper: 3 %)."""
    p_bot: float = 0.10
    """p_bot: fraction of an object's points forming its bottom set B_i^t (eq. 11; paper: 10 %)."""
    eps: float = 0.002
    """epsilon: contact tolerance, fraction of the scene diagonal (eq. 12; paper: 0.2 %)."""
    delta_max: float = 0.02
    """delta_max: cap on downward settling per correction, fraction of the diagonal (eq. 12; paper: 2 %)."""
    tau_contact: float = 0.03
    """tau_contact: inter-object contact distance, fraction of the diagonal (eq. 13; paper: 3 %)."""
    n_asm: int = 2
    """N_asm: assembly passes per frame, to resolve cascading support (paper: 2)."""
    plane_threshold: float = 0.005
    """RANSAC inlier band, fraction of the diagonal (not in the paper; depth noise sets it)."""
    ransac_iterations: int = 1000
    """RANSAC iterations per candidate plane (Open3D ``segment_plane``)."""
    ransac_points: int = 3000
    """RANSAC searches a seeded random subset of this many points (speed); the chosen plane is refined on all."""
    max_camera_roll_deg: float = 45.0
    """Camera-up prior, extended: a floor candidate must be filmed from above with its normal
    within this of the image vertical (the paper uses the camera only for the normal's sign)."""
    cap_static: bool = False
    """Apply delta_max to static objects too. The cap exists so a mover seen in flight is not
    snapped down; a static object is never in flight, so by default it settles fully (extension)."""
    offset_movers: bool = True
    """A mover that comes no closer than eps to any support in the whole video is offset (depth
    or scale bias), not in flight: its smallest gap is removed from every frame, uncapped, before
    the per-frame rule (extension; the paper caps every frame at delta_max)."""
    smooth_lambda: float = 10.0
    """Weight of the second differences (per frame^2) of a mover's corrected height while in contact;
    0 applies the per-frame corrections as they are (extension: the paper corrects each frame alone)."""
    contact_points: int = 2000
    """Area-uniform surface samples per object standing in for its vertices in eq. 11-13 (plus the
    vertices of coarse meshes): the bottom set is then a fraction of the surface, whatever the
    tessellation, and the cost per frame does not grow with the mesh."""
    support_min_normal_z: float = 0.5
    """An object surface supports another only where its normal has z >= this (cos 60 deg)."""
    level_tilt_deg: float = 15.0
    """An object standing on the ground whose nearest resting face (a face of its convex hull under
    its centre of mass) is tilted by at most this is turned to lie flat on it before contact
    projection; 0 turns nothing (extension: eq. 12 moves objects along gravity only, and a tilted
    object left on one edge tips over in simulation)."""
    level_min_tilt_deg: float = 0.5
    """... and tilted by more than this: a smaller tilt does not tip anything over, and a pose left
    as it was keeps the order in which contact projection settles near-level objects."""
    level_min_face: float = 0.005
    """Only hull faces of at least this fraction of the hull's area count as faces to lay an object
    on: the facets of a tessellated sphere do not (it rolls over them)."""
    level_hold_deg: float = 3.0
    """... unless that face holds the centre of mass's projection through a tilt of less than this (its
    height over the face times the tangent, inside the face): such a knife edge is left to the foot
    (``foot_max``). The strip of hull between a dumbbell's two rims holds it through 1.4 deg (0.9 mm at
    35 mm), and the dumbbell laid on it rolled 14 deg off in MuJoCo, whose CoACD hulls have no such strip
    (suite 4d seed 6); a cereal box completed from one view holds through 4.3 deg (real tabletop scene2),
    a 4 x 4 x 30 cm column through 7.6, a 6 x 4 x 16 cm box on its end through 14."""
    foot_max: float = 0.5
    """An object on the ground whose centre of mass is outside its contact with it (a hidden bottom
    filled down to the wrong plane, resting on a stray lump) gets a flat foot filling the space under
    it, up to this fraction of its height; 0 adds none (extension, see :mod:`ovow.physics.foot`).
    Half: a taller foot would be more invented than observed."""
    foot_tilt_deg: float = 10.0
    """... when its support polygon does not hold the centre of mass through a tilt of this much (the
    margin is the centre's height times its tangent): a polygon that holds it by a millimetre is a
    knife edge (a ridge under a rounded bottom), which the simulator's contact compliance tips over."""
    ground: str = "auto"
    """'auto': RANSAC on the cloud (or the objects' points when none is given); 'scene': keep scene.ground."""
    seed: int = 0
    """Seed of RANSAC and of the surface sampling (assembly is deterministic)."""

    def __post_init__(self):
        problems = []
        for name in ("p_contact", "p_bot"):
            if not 0.0 < getattr(self, name) <= 1.0:
                problems.append(f"{name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("eps", "delta_max", "tau_contact", "plane_threshold", "smooth_lambda", "max_camera_roll_deg",
                     "level_tilt_deg", "level_min_tilt_deg", "level_min_face", "level_hold_deg", "foot_max",
                     "foot_tilt_deg"):
            if not getattr(self, name) >= 0.0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("n_plane", "n_asm", "ransac_iterations", "ransac_points"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.contact_points < 100:
            problems.append(f"contact_points must be >= 100, got {self.contact_points}")
        if self.ground not in ("auto", "scene"):
            problems.append(f"ground must be 'auto' or 'scene', got {self.ground!r}")
        if problems:
            raise OvowError("invalid assembly config: " + "; ".join(problems) + " (see ovow.physics.config)")


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds of the MuJoCo stability check (:func:`ovow.physics.verify.verify`).

    The paper reports "simulation stability" and "valid scenes" (Tab. 4) without
    numeric definitions; these are ovow's, documented in :mod:`ovow.physics.verify`.
    """

    max_displacement: float = 0.02
    """Stable: no object's centre moves more than this (m) at any time of the run (2 cm)."""
    max_rotation_deg: float = 10.0
    """Stable: no object turns more than this (degrees) at any time of the run."""
    rest_speed: float = 0.01
    """At rest: final linear speed of the centre of mass below this (m/s), with the angular one below rest_angular_speed."""
    rest_angular_speed: float = 0.1
    """At rest: final angular speed below this (rad/s)."""
    contact_tol: float = 0.005
    """Valid: initial penetration and float gap at most this fraction of the scene diagonal (0.5 %, 2.5 eps)."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) > 0:
                raise OvowError(f"invalid verify config: {f.name} must be > 0, got {getattr(self, f.name)}")


def with_overrides(config, overrides: dict[str, Any]):
    """``config`` with fields replaced; an unknown name raises an error listing the valid ones."""
    names = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise OvowError(
            f"unknown {type(config).__name__} option(s) {unknown}; valid options are {sorted(names)}"
        )
    return dataclasses.replace(config, **overrides)


def field_docs(cls) -> dict[str, str]:
    """``{field: first sentence of its docstring}`` of a config dataclass (for CLI help)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
