"""Completion of the hidden side of an object's voxel occupancy (step 3 of :mod:`ovow.recon.mesh`).

The mesh stage hands over ``H``: the voxels no view saw as free space, inside the object's
anchor frustum and above its support. A view from one side leaves ``H`` holding a "shadow"
wedge behind the object and any cavity the object's own walls hide. Priors about
objects resting on a support remove them, each only where the seen surface agrees with it:

1. **Half turn** (every object). Most objects are symmetric under a half turn about a vertical
   axis (boxes, cylinders, bowls, bottles, balls), so the hidden side is the rotated seen side:
   keep ``H ∩ rot180(H)``. The axis is the one that maps the observed surface into ``H`` with the
   fewest "violations" (reflected surface landing in seen free space), the one nearest the centre of
   the seen footprint among equally good axes (the surface every view saw counts). The mesh stage then
   puts each hidden face where its seen twin's fused TSDF says (:func:`mirrored_tsdf`), not at the
   carving margin of ``H``. Where both a voxel and its image are hidden (a nearer object hides the space
   in front of a box's corner, and the shadow behind it), the half turn alone keeps fins: what is kept
   must also lie inside the convex hull of the seen surface, its half turn, and both dropped onto the
   support (:func:`_in_symmetric_hull`).
2. **Revolution** (when the surface fits it). Cans, cups, vases, tubes and cones are surfaces of
   revolution: rotating the observed surface by any angle about the axis keeps it in ``H``. When
   it does (``revolution_max_violation``), a voxel stays only when its ring about the axis is in
   ``H``: free space seen on part of a ring (``revolution_free_fraction``: the inside of a cup's
   far wall) empties the whole ring. A seen appendage that leaves ``H`` at most angles (a mug's
   handle, ``revolution_max_appendage``) is left out of the test; the band keeps it. An object that
   fails is tested again with the space a nearer object hides beyond its mask's outline counted as not
   seen free (``revolution_behind_others``: a bowl whose side a vase hides); when it passes, its rings
   may reach into that space.
   In the ``(radius, height)`` profile, free space seen inside a wall (a cavity opening: the
   profile has seen wall further out at that height) is continued downwards through the part
   no view could see -- the cup's interior hidden behind its near wall -- down to the first
   seen surface or to a floor ``cavity_floor`` above the support. The continuation never
   crosses voxels hidden by another object (a box standing on a can hides the can's top), so
   occlusion by neighbours never hollows a solid.
   The axis of revolution is then fitted to the seen outside, slab by slab (:func:`_revolution_axis`:
   the half-turn search resolves it only to a voxel), and where the depth samples show the outside
   radius of a height the solid ends there (:func:`_seen_radii`; a ring's outer cells are in ``H`` up
   to the carving margin beyond the surface).
3. **Vessel** (within revolution). When the wall around such an opening is thin
   (``vessel_max_wall``), the seen free space is also grown sideways under the hidden wall, up to
   that wall thickness inside the outermost seen surface of each height: a vase's belly, wider
   than its neck, is hollow too (:func:`_vessel_interior`). The wall is measured from the depth
   samples where the far wall's inside is seen through the opening, and the interior ends that far
   inside the seen outside, to the voxel, also where a neighbour hides the outside (the wall goes on
   straight down) and the rings behind it. Without that measurement, rings a neighbour hides over
   ``vessel_hidden_fraction`` of their voxels stop the growth (the "opening" may be the free space
   above a solid whose top another object hides).

4. **Lying revolution** (when the standing test fails). A dumbbell, or a can or bottle on its side, is a
   surface of revolution about a horizontal axis; lying on its widest rings, the axis is half way up its
   seen top, so only its direction and its offset across it are searched (:func:`_lying_axis`). When the
   turned surface stays in ``H`` as a standing body's must, rings about that axis seen free are emptied
   and the solid ends at the seen outside of each slice: the space under a dumbbell's bar, which its near
   disc or a box in front hides, is not kept (:func:`_lying_kept`).

All keep the band just behind the observed surface (``band_voxels``), so asymmetric parts that
were seen (a mug handle) survive; inside a vessel the band is not kept (the band of the rim's inner
face would close a narrow neck).
"""

from __future__ import annotations

import logging

import numpy as np

from ovow.recon.geometry import horizontal_basis

log = logging.getLogger("ovow.recon")

#: rotations (degrees) at which the observed surface is tested for revolution symmetry
_REVOLUTION_TEST_ANGLES = (45.0, 90.0, 135.0, 225.0, 270.0, 315.0)
#: voxels: the revolution axis is fitted to the top slab's points within this of its outermost radius
_TOP_RIM_VOXELS = 2.5
#: a surface point whose turned copies leave ``H`` at this many of the test angles, a quarter turn among them, is off
#: every ring (a handle)
_APPENDAGE_ANGLES = 4
#: surface points this far round behind the axis (cosine of the angle from the camera's side) are a far
#: wall's inside seen through an opening (a vase's shoulder is seen to -0.24)
_FAR_WALL_COS = -0.5
#: height slabs of the revolution-axis fit (each its own radius)
_REVOLUTION_SLABS = 8
#: voxels between the first candidates of the half-turn search's fine grid: a thin wall turned about an axis a
#: centimetre off lands outside ``H``, so the wide grid (a fifth of the object apart) can miss the axis
#: altogether (suite 4d seed 4's bowl, GT masks: the best axis was 4 cm off, 60 % of the turned surface outside
#: ``H`` against 1 % at the true axis; Obj-IoU 0.47 -> 0.74) ...
_AXIS_FINE_VOXELS = 3
#: ... and the fine grid's axis is taken only where its violations are this much fewer: elsewhere its finer
#: candidates find the least kept volume at a rugged sub-voxel optimum as often as not (seed 9's refused tube:
#: 6.4 % against 6.6 %, and a thinner wall, IoU 0.22 against 0.47; seed 11's bracket 0.54 against 0.58)
_AXIS_FINE_GAIN = 0.05
#: directions across the support searched first for the axis of a body of revolution lying on its side (5 deg
#: apart, then refined), and the turns (degrees) that score them
_LYING_DIRECTIONS = 36
_LYING_SEARCH_ANGLES = (90.0, 180.0, 270.0)
#: candidate axes scored at once (memory: batch x probe points x 3 floats)
_AXIS_BATCH = 64
#: profile cells a vessel's grown interior reaches out towards its wall past where the flood stopped (at the far
#: wall's seen inside, a cell or two short of the wall). A sloped wall (a bowl's) is wider across a row than the
#: wall measured, so this cuts into it: one cell gave a bowl back 0.06 IoU and cost tubes and a mug as much
_WALL_REACH_CELLS = 2


def complete(grid, occ: np.ndarray, tsdf: np.ndarray, observed: np.ndarray, foreign: np.ndarray,
             surface_pts: np.ndarray, up: np.ndarray, support_d: float | None, config,
             eye: np.ndarray | None = None, unknown: np.ndarray | None = None,
             also_seen: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Completed occupancy (N,) bool over the grid (see module docstring), and the half-turn axis point (3,)
    when the half turn completed it, alone or with a lying revolution (None for a standing surface of revolution: its
    seen radii bound it already).

    Parameters
    ----------
    grid : the mesh stage's voxel grid (``shape``, ``voxel``, ``centers``, ``lookup``)
    occ : (N,) bool, ``H``: not seen free, in the frustum, above the support
    tsdf : (N,) float32, fused TSDF in truncation units (negative behind the seen surface)
    observed : (N,) bool, the TSDF has weight
    foreign : (N,) bool, voxels in ``H`` only because another object hides them in the anchor view
    surface_pts : (P, 3) observed surface points of the anchor, fusion frame
    up : (3,) unit normal of the support, fusion frame
    support_d : support plane offset (``up . x + d = 0``), None when no support is known
    config : :class:`~ovow.recon.mesh.MeshConfig`
    eye : (3,) the anchor camera's centre, fusion frame (the revolution axis is fitted to the surface
        facing it); None: the half-turn axis is kept
    unknown : (N,) bool, voxels outside ``H`` that no view saw free (hidden behind another object):
        they do not make a ring free
    also_seen : (Q, 3) surface points that other views saw and the anchor did not, fusion frame: they place
        the half-turn axis and bound its completion too
    """
    from scipy import ndimage

    # tolerate one voxel of discretisation when testing moved surface points
    tolerant = ndimage.binary_dilation(occ.reshape(grid.shape), iterations=1).ravel()
    rng = np.random.default_rng(0)
    h_pts = grid.centers(np.flatnonzero(occ))
    probe_h = h_pts[rng.choice(len(h_pts), min(len(h_pts), 4000), replace=False)]
    probe_s = surface_pts[rng.choice(len(surface_pts), min(len(surface_pts), 1000), replace=False)]
    axis = _half_turn_axis(grid, tolerant, probe_s, probe_h, up, config.symmetry_slack)
    hollow = np.zeros_like(occ)
    # a vertical axis is only known with a support; without one "up" is a camera guess
    tested = config.revolution_completion and support_d is not None
    revolves = False
    if tested:
        # space another object hides is not seen free: it does not empty a ring, nor count against a lying axis
        # (a box in front of a dumbbell's bar)
        not_free = tolerant if unknown is None else tolerant | unknown
        violation, appendage, left_out = _revolution_violation(grid, tolerant, probe_s, axis, up, config)
        log.debug("revolution test: %.1f %% of the rotated surface leaves H (appendage %.1f %% of it, %s)",
                  100 * violation, 100 * appendage, "left out" if left_out else "counted")
        revolves = violation <= config.revolution_max_violation
        if not revolves and config.revolution_behind_others and unknown is not None and unknown.any():
            # H ends at our mask's outline, but a neighbour in front can hide a side of us beyond it (a bowl
            # whose right half a vase hides): turned into that space the seen surface is not seen free
            hidden_axis = _half_turn_axis(grid, not_free, probe_s, probe_h, up, config.symmetry_slack)
            hidden_violation = _revolution_violation(grid, not_free, probe_s, hidden_axis, up, config)[0]
            log.debug("revolution test with the space others hide: %.1f %% leaves it", 100 * hidden_violation)
            if hidden_violation <= config.revolution_max_violation:
                revolves, axis = True, hidden_axis
                occ, foreign = occ | unknown, foreign | unknown
    if revolves:
        if eye is not None:
            axis = _revolution_axis(surface_pts, up, axis, eye, grid.voxel)
        revolved, hollow = _revolved(grid, occ, not_free, tsdf, observed, foreign, axis, up, support_d,
                                     config, surface_pts, eye)
        keep = _half_turn_kept(grid, occ, axis, up) & revolved
        mirror = None
    else:
        if also_seen is not None and len(also_seen):
            # the half turn's axis is placed with what the other views saw too; the revolution test keeps the
            # anchor's: a thin wall turned about an axis 2 mm off leaves H (a pipe: 1.4 % -> 11.5 %)
            extra = also_seen[rng.choice(len(also_seen), min(len(also_seen), 1000), replace=False)]
            axis = _half_turn_axis(grid, tolerant, np.concatenate([probe_s, extra]), probe_h, up,
                                   config.symmetry_slack)
        keep = _half_turn_kept(grid, occ, axis, up)
        mirror = axis
        if tested and config.lying_revolution:
            lying = _lying_axis(grid, not_free, probe_s, up, support_d, config)
            if lying is not None:
                keep &= _lying_kept(grid, not_free, *lying, up, support_d, config, surface_pts, eye)
    if mirror is not None and support_d is not None and config.symmetric_hull:
        pts = surface_pts if also_seen is None else np.concatenate([surface_pts, also_seen])
        keep &= _in_symmetric_hull(grid, keep, pts, mirror, up, support_d, config.hull_tol_voxels)
    # the TSDF reaches ``trunc_voxels`` behind the seen surface, more than a cup's wall: keep less of it
    behind = observed & (tsdf * config.trunc_voxels >= -config.band_voxels)
    band = ndimage.binary_dilation(behind.reshape(grid.shape), iterations=1).ravel()
    # ... and none of it inside a vessel: the band of the rim's inner face would close a narrow neck
    return occ & (keep | (band & ~hollow)), mirror


def _in_symmetric_hull(grid, keep: np.ndarray, surface_pts: np.ndarray, axis: np.ndarray, up: np.ndarray,
                       support_d: float, tol_voxels: float) -> np.ndarray:
    """(N,) bool: voxels of ``keep`` inside the convex hull of the seen surface, its half turn and both
    dropped onto the support, grown by ``tol_voxels``."""
    from scipy.spatial import ConvexHull, QhullError

    both = np.concatenate([surface_pts, _rotate(surface_pts, axis, up, np.pi)])
    dropped = both - (both @ up + support_d)[:, None] * up
    try:
        hull = ConvexHull(np.concatenate([both, dropped]))
    except QhullError:
        return np.ones_like(keep)
    idx = np.flatnonzero(keep)
    c = grid.centers(idx)
    inside = np.ones(len(idx), bool)
    for eq in hull.equations:
        inside &= c @ eq[:3] + eq[3] <= tol_voxels * grid.voxel
    out = np.zeros_like(keep)
    out[idx[inside]] = True
    return out


def mirrored_tsdf(grid, tsdf: np.ndarray, observed: np.ndarray, index: np.ndarray, axis: np.ndarray, up: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The fused TSDF at the half-turn images of voxels ``index`` (K,) about ``axis``, and whether it was observed there
    (K,) bool: a hidden face of a symmetric object is where its seen twin is, to the TSDF's precision."""
    flat, inside = _half_turn_image(grid, index, axis, up)
    seen = inside & observed[flat]
    return np.where(seen, tsdf[flat], 1.0), seen


def _rotate(points: np.ndarray, axis_point: np.ndarray, up: np.ndarray, angle: float) -> np.ndarray:
    """Rotate points (P, 3) by ``angle`` radians about the line through ``axis_point`` along ``up``."""
    rel = points - axis_point
    along = (rel @ up)[:, None] * up
    ortho = rel - along
    return axis_point + along + np.cos(angle) * ortho + np.sin(angle) * np.cross(up, ortho)


def _revolution_violation(grid, tolerant: np.ndarray, probe: np.ndarray, axis: np.ndarray, up: np.ndarray,
                          config) -> tuple[float, float, bool]:
    """How far the surface probe (P, 3) is from a surface of revolution about ``axis``: the largest share,
    over the test angles, of turned points that leave ``tolerant``; the share of the probe that is a seen
    appendage; and whether it was left out of that count.

    A mug's handle leaves ``H`` at most of the angles, quarter turns included, while its body never does:
    those points (``_APPENDAGE_ANGLES``) are left out when they are at most ``revolution_max_appendage`` of
    the probe. A square box's corners fail at the four odd multiples of 45 deg only (a quarter turn maps the
    box onto itself), so they are no appendage; on an oblong box most of the faces fail at some angle too,
    so the rest still fails the test.
    """
    outside = np.empty((len(_REVOLUTION_TEST_ANGLES), len(probe)), bool)
    for k, angle in enumerate(_REVOLUTION_TEST_ANGLES):
        flat, inside = grid.lookup(_rotate(probe, axis, up, np.radians(angle)))
        outside[k] = ~(inside & tolerant[flat])
    quarter = [k for k, angle in enumerate(_REVOLUTION_TEST_ANGLES) if angle % 90.0 == 0.0]
    appendage = (outside.sum(axis=0) >= _APPENDAGE_ANGLES) & outside[quarter].any(axis=0)
    share = float(appendage.mean())
    used = 0.0 < share <= config.revolution_max_appendage
    rest = outside[:, ~appendage] if used else outside
    return float(rest.mean(axis=1).max()), share, used


def _half_turn_axis(grid, tolerant, probe_s, probe_h, up, slack: float) -> np.ndarray:
    """A point of the best vertical half-turn axis: fewest violations of the surface probe ``probe_s``, then
    nearest the centre of its footprint across the support (``probe_h``, the ``H`` probe, spans the search).

    Violations are counted to the voxel, so a box's axis is only known to a few millimetres by them; the
    least kept volume decided among the ties before and drew the axis to the camera's side, each hidden face
    a voxel or so inside (a tray's far wall 3 mm too thick, IoU 0.75 -> 0.79); the seen footprint (a box's top, a
    tray's rim) is centred on the axis where its extent is seen, and no nearer than it otherwise.
    """

    def scores(axes: np.ndarray) -> np.ndarray:
        """Violation fractions (C,) for candidate axis points (C, 3), in batches."""
        kept = np.zeros(len(axes))
        for k in range(0, len(axes), _AXIS_BATCH):
            batch = axes[k:k + _AXIS_BATCH]
            rel = probe_s[None] - batch[:, None]  # (C, P, 3)
            turned = batch[:, None] + 2 * (rel @ up)[..., None] * up - rel
            flat, inside = grid.lookup(turned.reshape(-1, 3))
            kept[k:k + len(batch)] = (inside & tolerant[flat]).reshape(len(batch), -1).mean(axis=1)
        return 1.0 - kept

    def search(start: np.ndarray, coarse: float, count: int) -> tuple[np.ndarray, float]:
        """Coarse candidates ``count`` steps either side of ``start``, then finer around the best: (axis, violation)."""
        best, floor = start, None
        for step, n in ((coarse, count), (grid.voxel * 2, 3), (grid.voxel / 2, 3)):
            offsets = step * np.arange(-n, n + 1)
            da, db = (g.ravel() for g in np.meshgrid(offsets, offsets))
            axes = best + da[:, None] * a + db[:, None] * b
            violation = scores(axes)
            floor = violation.min() if floor is None else min(floor, violation.min())
            admissible = np.flatnonzero(violation <= floor + slack)
            off = (axes[admissible] - centre) @ basis
            best = axes[admissible[np.argmin(np.einsum('ij,ij->i', off, off))]]
        return best, float(floor)

    # search the axis in the plane orthogonal to up: coarse over the object (a fifth of it apart), then finer
    # around the best. A thin wall turned about an axis a centimetre off lands outside H, so that grid can
    # step over the axis: a grid of a few voxels' steps replaces it where it finds clearly fewer violations
    a, b = horizontal_basis(up)
    basis = np.stack([a, b], axis=1)
    span = 0.5 * float(np.ptp(probe_h @ basis, axis=0).max())
    start = probe_s.mean(axis=0)
    uv = probe_s @ basis
    centre = start + (0.5 * (uv.min(axis=0) + uv.max(axis=0)) - start @ basis) @ basis.T
    wide, v_wide = search(start, max(span / 5, grid.voxel), 5)
    step = _AXIS_FINE_VOXELS * grid.voxel
    if step * 5 >= span or v_wide <= _AXIS_FINE_GAIN:
        return wide  # the same grid, or nothing the fine one could replace it for
    fine, v_fine = search(start, step, int(np.ceil(span / step)))
    return fine if v_fine < v_wide - _AXIS_FINE_GAIN else wide


def _revolution_axis(points: np.ndarray, up: np.ndarray, start: np.ndarray, eye: np.ndarray,
                     voxel: float) -> np.ndarray:
    """A point of the vertical axis that best fits ``points`` (P, 3) as a surface of revolution.

    The half-turn search resolves the axis only to about a voxel through violation counts, and a
    revolved hidden side doubles the error (its wall lands twice as far off). Here the seen surface
    on the camera's side of the axis (``eye``: the far wall's inside, seen through an opening, and
    the near outside fit one circle of a middle radius 2.5 mm off) is cut into height slabs, each a
    circle of its own radius about one shared axis, fitted robustly; the top slab's points well inside
    its outermost radius (a can's top face) are left out. Returns ``start`` when the fit is not
    constrained (too few points, a far move).
    """
    from scipy.optimize import least_squares

    a, b = horizontal_basis(up)
    rel = points - start
    uv, h = rel @ np.stack([a, b], axis=1), rel @ up
    toward = (eye - start) @ np.stack([a, b], axis=1)
    front = uv @ toward > 0.0
    uv, h = uv[front], h[front]
    if len(h) < 100:
        return start
    edges = np.linspace(h.min(), h.max() + 1e-9, _REVOLUTION_SLABS + 1)
    slab = np.clip(np.searchsorted(edges, h, side="right") - 1, 0, _REVOLUTION_SLABS - 1)
    counts = np.bincount(slab, minlength=_REVOLUTION_SLABS)
    use = counts[slab] >= 20
    if use.sum() < 100:
        return start
    uv, slab = uv[use], slab[use]
    # each slab starts at its outermost radius: the outside wall (a cup's inside, a can's top are nearer)
    r0 = np.array([np.percentile(np.linalg.norm(uv[slab == k], axis=1), 95) if (slab == k).any() else 0.0
                   for k in range(_REVOLUTION_SLABS)])
    # the top slab of a body seen from above is mostly its top face, points at every radius that a circle fits about
    # as well anywhere: only its outside takes part (suite 4d seed 3's can: 1,710 of 2,572 points, the arcs of its
    # wall short where a neighbour hides it, the axis 5.6 mm off). Lower slabs keep theirs: a mug's handle is the
    # outermost part of its slabs, and its body is what they fit
    top_face = (slab == _REVOLUTION_SLABS - 1) & (np.linalg.norm(uv, axis=1) < r0[-1] - _TOP_RIM_VOXELS * voxel)
    uv, slab = uv[~top_face], slab[~top_face]

    def residuals(x, uv, slab):
        return np.linalg.norm(uv - x[:2], axis=1) - x[2:][slab]

    x0 = np.concatenate([[0.0, 0.0], r0])
    # a redescending loss first (other radii in a slab: the top face, a far wall's inside), then a plain
    # fit to the points within half a voxel of it
    fit = least_squares(residuals, x0, loss="cauchy", f_scale=voxel / 4, args=(uv, slab))
    near = np.abs(residuals(fit.x, uv, slab)) < voxel / 2
    if near.sum() < 100:
        return start
    fit = least_squares(residuals, fit.x, args=(uv[near], slab[near]))
    shift = fit.x[:2]
    if not fit.success or np.linalg.norm(shift) > 4 * voxel:  # a short arc: the centre is ill-posed
        return start
    return start + shift[0] * a + shift[1] * b


def _lying_axis(grid, tolerant: np.ndarray, probe: np.ndarray, up: np.ndarray, support_d: float, config
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """A horizontal axis (a point (3,), a unit direction (3,)) about which the seen surface ``probe`` (P, 3) is a
    surface of revolution lying on the support (a dumbbell, a can or a bottle on its side); None when none is.

    Lying on its widest rings, such a body has its axis half way up its top, so only the direction across the
    support and the offset across that direction are searched: coarse, then finer around the best, by the share
    of the probe's quarter and half turns that leave ``H``. The best must then pass the test a standing body of
    revolution passes (:func:`_revolution_violation`).
    """
    a, b = horizontal_basis(up)
    top = float(np.max(probe @ up)) + support_d  # the seen top, above the support
    if top < 4 * grid.voxel:
        return None
    centre = probe.mean(axis=0)
    centre += (0.5 * top - support_d - centre @ up) * up  # half way up (up . x + d = top / 2)

    def violations(theta: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Share of turned probe points outside ``tolerant`` (C,) for directions ``theta`` (C,) rad, offsets (C,) m."""
        w = np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * b
        points = centre + offset[:, None] * np.cross(up, w)
        out = np.zeros(len(theta))
        for k in range(0, len(theta), _AXIS_BATCH):
            wk, pk = w[k:k + _AXIS_BATCH, None], points[k:k + _AXIS_BATCH, None]
            rel = probe[None] - pk
            along = np.sum(rel * wk, axis=2, keepdims=True) * wk
            ortho = rel - along
            across = np.cross(wk, ortho)
            for angle in np.radians(_LYING_SEARCH_ANGLES):
                flat, inside = grid.lookup((pk + along + np.cos(angle) * ortho + np.sin(angle) * across).reshape(-1, 3))
                out[k:k + len(wk)] += 1.0 - (inside & tolerant[flat]).reshape(len(wk), -1).mean(axis=1)
        return out / len(_LYING_SEARCH_ANGLES)

    # the axis lies within a radius (half the top) of the seen surface across it; a thin bar turned about an
    # axis a few millimetres off leaves H, so the first offsets are two voxels apart
    theta, offset = 0.0, 0.0
    reach = int(np.ceil(0.25 * top / grid.voxel))
    for d_theta, n_theta, d_off, n_off in ((np.pi / _LYING_DIRECTIONS, _LYING_DIRECTIONS // 2, 2 * grid.voxel, reach),
                                           (np.radians(1.25), 2, grid.voxel, 2), (np.radians(0.5), 1, grid.voxel / 2, 1)):
        tt, oo = np.meshgrid(theta + d_theta * np.arange(-n_theta, n_theta + 1), offset + d_off * np.arange(-n_off, n_off + 1))
        score = violations(tt.ravel(), oo.ravel())
        theta, offset = tt.ravel()[np.argmin(score)], oo.ravel()[np.argmin(score)]
    w = np.cos(theta) * a + np.sin(theta) * b
    point = centre + offset * np.cross(up, w)
    violation, appendage, left_out = _revolution_violation(grid, tolerant, probe, point, w, config)
    log.debug("lying revolution test: %.1f %% of the rotated surface leaves H about an axis at %.0f deg "
              "(appendage %.1f %%, %s)", 100 * violation, np.degrees(theta) % 180.0, 100 * appendage,
              "left out" if left_out else "counted")
    return (point, w) if violation <= config.revolution_max_violation else None


def _lying_kept(grid, not_free: np.ndarray, point: np.ndarray, direction: np.ndarray, up: np.ndarray,
                support_d: float, config, surface_pts: np.ndarray, eye: np.ndarray | None) -> np.ndarray:
    """(N,) bool: voxels whose ring about the lying axis was not seen free (below the support is not free: the
    widest rings touch it), and no farther from the axis than the seen outside of their slice (``surface_pts``
    on the side of the anchor camera's centre ``eye``, :func:`_seen_radii`)."""
    h, rho, ri, hi, per_cell = _rings(grid, point, direction)
    x, y, z = (grid.origin[k] + grid.voxel * np.arange(grid.shape[k], dtype=np.float32) for k in range(3))
    below = (x[:, None, None] * up[0] + y[None, :, None] * up[1] + z[None, None, :] * up[2]).ravel() + support_d < 0.0
    count = per_cell(None)
    kept = ~_free_rings(count, per_cell(not_free | below), config)[ri, hi]
    if eye is not None:
        # ... and the solid ends at the seen outside, as a standing one's (a revolved far side keeps ring cells up
        # to the carving margin: captured dumbbells 0.715 -> 0.735, 0.786 -> 0.797)
        outer_r, _ = _seen_radii(surface_pts, point, direction, eye, h.min(), count.shape[1], grid.voxel)
        known = np.isfinite(outer_r)[hi]
        kept[known] &= rho[known] <= outer_r[hi[known]]
    return kept


def _half_turn_image(grid, index: np.ndarray, axis: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat index of the voxel holding the half-turn image of each voxel ``index`` (K,), and whether it is in the grid."""
    return grid.lookup(_rotate(grid.centers(index), axis, up, np.pi))


def _half_turn_kept(grid, occ: np.ndarray, axis: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(N,) bool: voxels of ``H`` whose half-turn image is in ``H``."""
    h_idx = np.flatnonzero(occ)
    flat, inside = _half_turn_image(grid, h_idx, axis, up)
    kept = np.zeros_like(occ)
    kept[h_idx[inside & occ[flat]]] = True
    return kept


def _rings(grid, axis: np.ndarray, direction: np.ndarray):
    """Each voxel's height along the line through ``axis`` along ``direction`` and distance from it (N,), its
    profile cell (radius and height indices, (N,) each, a voxel a cell), and ``per_cell(weights)``: (R, H) sums
    of per-voxel weights (None: counts) over the rings. From the grid's three 1-D coordinates, not its centres."""
    x, y, z = (grid.origin[k] - axis[k] + grid.voxel * np.arange(grid.shape[k], dtype=np.float32) for k in range(3))
    x, y, z = x[:, None, None], y[None, :, None], z[None, None, :]
    h = (x * direction[0] + y * direction[1] + z * direction[2]).ravel()
    rho = np.sqrt(np.maximum((x * x + y * y + z * z).ravel() - h * h, 0.0))
    ri = (rho / grid.voxel).astype(np.int64)
    hi = np.rint((h - h.min()) / grid.voxel).astype(np.int64)
    nr, nh = int(ri.max()) + 1, int(hi.max()) + 1
    cell = ri * nh + hi

    def per_cell(weights) -> np.ndarray:
        return np.bincount(cell, weights=weights, minlength=nr * nh).reshape(nr, nh)

    return h, rho, ri, hi, per_cell


def _free_rings(count: np.ndarray, not_free: np.ndarray, config) -> np.ndarray:
    """(R, H) bool: rings seen free over more than ``revolution_free_fraction`` of their voxels, from the rings'
    voxel counts and counts of voxels not seen free (R, H) (not one stray voxel; not those another object hides:
    inside a tube standing on a can, the can's unseen top would start a cavity down through the can)."""
    return count - not_free > np.maximum(config.revolution_free_fraction * count, 0.5)


def _revolved(grid, occ, not_free, tsdf, observed, foreign, axis, up, support_d: float, config,
              surface_pts: np.ndarray, eye: np.ndarray | None):
    """(N,) bool voxels whose ring about the axis is in ``H``, less the continued cavities; and (N,) bool
    the voxels of a vessel's interior (see :func:`_vessel_interior`). ``not_free`` (N,) bool: the voxels
    not seen free (the tolerant ``H``, and those another object hides)."""
    h, rho, ri, hi, per_cell = _rings(grid, axis, up)
    count = per_cell(None)
    nh = count.shape[1]
    free = _free_rings(count, per_cell(not_free), config)
    wall = per_cell(observed & (tsdf <= 0.0)) > 0  # seen surface, or just behind it
    blocked = wall | (per_cell(foreign) > 0)
    height = h.min() + np.arange(nh) * grid.voxel + (axis @ up + support_d)  # above the support
    floor = height <= config.cavity_floor
    # a cavity opening: free at a height where seen wall lies further out
    outer_wall = np.flip(np.logical_or.accumulate(np.flip(wall, axis=0), axis=0), axis=0)
    enclosed = np.zeros_like(wall)
    enclosed[:-1] = outer_wall[1:]
    cavity = free & enclosed
    for k in range(nh - 2, -1, -1):  # downwards, one layer at a time
        cavity[:, k] |= cavity[:, k + 1] & ~blocked[:, k] & ~floor[k]
    surface = per_cell(observed & (np.abs(tsdf) * config.trunc_voxels <= 1.0)) > 0
    by_neighbour = per_cell(foreign)
    hidden = by_neighbour > config.vessel_hidden_fraction * count
    outer_r, wall_r = _seen_radii(surface_pts, axis, up, eye, h.min(), nh, grid.voxel)
    vessel = _vessel_interior(free & enclosed, surface, hidden, floor, grid.voxel, config, outer_r, wall_r,
                              (by_neighbour > 0).any(axis=0))
    inside = vessel[ri, hi]
    known = np.isfinite(outer_r)[hi]
    if np.isfinite(wall_r):
        # where the outside was seen, the interior ends one wall inside it, to the voxel (not the profile
        # cell); never thinner than a voxel, which marching cubes could not close
        ends = known & inside
        inside[ends] = rho[ends] < (outer_r[hi[ends]] - max(wall_r, grid.voxel))
    # ... and the solid ends at the seen outside: a ring's outer cells are in H up to the carving margin
    # beyond the surface, and the revolved far side would keep them (a pipe 2 mm too wide behind)
    beyond = np.zeros_like(known)
    beyond[known] = rho[known] > outer_r[hi[known]]
    empty = (free | cavity)[ri, hi] | inside | beyond
    return occ & ~empty, inside


def _seen_radii(points: np.ndarray, axis: np.ndarray, up: np.ndarray, eye: np.ndarray | None, h0: float, nh: int,
                voxel: float) -> tuple[np.ndarray, float]:
    """The outside radius (m) per profile row, NaN where unseen, and the wall thickness (m), NaN when not seen.

    From the seen surface points (P, 3): the outside is the outermost of those on the camera's side of
    the axis (the TSDF's surface cells reach 1-2 voxels beyond it at the silhouette, where the projective
    distance is short; the depth samples are exact to the sensor's noise). The wall is the outside less
    the radius of the far wall's inside, seen through the opening well behind the axis (a vase's
    shoulder, sloping inwards, is seen a little behind it too), median over the rows that show both.
    """
    outer = np.full(nh, np.nan)
    if eye is None or len(points) == 0:
        return outer, float("nan")
    rel = points - axis
    h = rel @ up
    flat = rel - h[:, None] * up
    rho = np.linalg.norm(flat, axis=1)
    toward = (eye - axis) - ((eye - axis) @ up) * up
    cos = flat @ (toward / max(float(np.linalg.norm(toward)), 1e-12)) / np.maximum(rho, 1e-12)
    row = np.rint((h - h0) / voxel).astype(np.int64)
    inner = np.full(nh, np.nan)
    for k in np.unique(row[(row >= 0) & (row < nh)]):
        at = row == k
        if (at & (cos > 0.0)).sum() >= 3:
            outer[k] = np.percentile(rho[at & (cos > 0.0)], 90)
        far = at & (cos < _FAR_WALL_COS)
        if far.sum() >= 3 and np.isfinite(outer[k]):
            inner[k] = np.median(rho[far])
    walls = outer - inner
    walls = walls[np.isfinite(walls) & (walls > 0.5 * voxel)]
    return outer, float(np.median(walls)) if len(walls) >= 2 else float("nan")


def _vessel_interior(opening: np.ndarray, surface: np.ndarray, foreign: np.ndarray, floor: np.ndarray,
                     voxel: float, config, outer_r: np.ndarray, wall_r: float, behind: np.ndarray) -> np.ndarray:
    """(R, H) bool profile cells of a thin-walled vessel's hidden interior (cup, vase, pipe).

    Free space seen through an opening (``opening``) is grown down and outwards through the
    hidden part of the profile, up to the wall thickness measured at the opening inside the
    outermost seen surface of each height: a vase's belly wider than its neck is hollow too.
    Applies only when that thickness is at most ``vessel_max_wall`` (a torus's hole is bounded
    by its whole tube: not a vessel). The growth never crosses seen surface or the floor
    ``cavity_floor`` above the support; nor cells hidden by another object (``foreign``), unless the
    wall was measured.

    ``outer_r`` (H,) and ``wall_r`` (see :func:`_seen_radii`), where not NaN, replace the profile's cell
    counts: a cell is passable when its inner edge lies a wall inside the seen outside (below the lowest
    seen outside, the lowest one's, when ``behind`` (H,) bool, the rows where another object hides a voxel,
    holds a row below it).
    """
    nr = surface.shape[0]
    r = np.arange(nr)[:, None]
    outer = np.where(surface.any(axis=0), nr - 1 - np.argmax(surface[::-1], axis=0), -1)  # (H,) outermost seen radius
    rows = np.flatnonzero(opening.any(axis=0) & (outer >= 0))
    if len(rows) == 0:
        return np.zeros_like(opening)
    widest = nr - 1 - np.argmax(opening[::-1, rows], axis=0)
    # the seen free space ends a cell short of the wall (H was dilated by one for the free test) and the
    # outermost surface cell holds voxels up to one outside the surface: two cells are not wall
    wall = max(int(np.ceil(np.median(outer[rows] - widest))) - 2, 1)
    measured = np.isfinite(wall_r)
    if (wall_r if measured else wall * voxel) > config.vessel_max_wall:
        return np.zeros_like(opening)
    inward = r + wall < outer[None, :]
    if measured:
        # when a neighbour in front hides the outside below the lowest seen one, the wall goes on straight down;
        # not when the object hides it itself (a bowl's underside curves in below its seen belly: filled down,
        # the interior cut through it, and the bowl's remains dropped 1.2 cm onto the table)
        rows = np.flatnonzero(np.isfinite(outer_r))
        if len(rows) and behind[:rows.min()].any():
            outer_r = _filled_down(outer_r)
        seen = np.isfinite(outer_r)
        inward[:, seen] = r * voxel < (outer_r[seen] - wall_r)[None, :]
    open_ = inward & ~floor[None, :]
    if not measured:
        # with no far wall seen, a "vessel" may be a solid whose top another object hides (a can under a tube)
        open_ &= ~foreign
    passable = open_ & ~surface
    grown = opening & passable
    while True:  # flood down and sideways (the profile is small: tens of cells a side)
        step = np.zeros_like(grown)
        step[:, :-1] |= grown[:, 1:]
        step[1:] |= grown[:-1]
        step[:-1] |= grown[1:]
        step &= passable & ~grown
        if not step.any():
            break
        grown |= step
    # the seen inside of the far wall is surface, and the growth stops a cell or two short of it: each grown
    # row reaches out to the wall, sideways only (no leak down past a seen floor)
    for _ in range(_WALL_REACH_CELLS):
        step = np.zeros_like(grown)
        step[1:] = grown[:-1]
        grown |= step & open_
    return grown


def _filled_down(values: np.ndarray) -> np.ndarray:
    """(H,) per-row values, bottom row first, with each NaN below a finite row given the nearest finite value above."""
    out = values.copy()
    for k in range(len(out) - 2, -1, -1):
        if np.isnan(out[k]):
            out[k] = out[k + 1]
    return out
