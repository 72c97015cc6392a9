"""Deformable tracking: one template mesh, a global rigid pose plus per-vertex motion per frame.

This is the CPU default in the role the paper gives Motion324 (section 3.2.2) and the
decomposition of eq. 11: world mesh at frame t = ``poses[t]`` applied to ``vertices[t]``.

Method (embedded deformation, fitted with torch autograd on the CPU):

1. The template (watertight, object frame) is covered by ``n_nodes`` graph nodes
   (farthest-point samples); every vertex follows its ``k`` nearest nodes with
   normalised Gaussian weights, so the unknowns are ``n_nodes x 3`` node offsets, not
   ``V x 3`` vertex offsets: smooth by construction and fast.
2. Frame by frame, outward from the anchor frame in both directions (like the rigid
   tracker, eq. 7), the previous frame's world mesh is deformed to the masked depth
   points of the new frame. Each outer iteration fixes correspondences (ICP style):
   observed point -> nearest deformed vertex (point-to-plane, robustly truncated) and
   camera-facing vertex -> nearest observed point; the inner L-BFGS minimises
   ``data + w_smooth * graph Laplacian(offsets) + w_temporal * |offsets|^2 + w_volume * shift^2``.
   The Laplacian regulariser is what carries the unseen side along with the seen one; the
   volume term (``shift`` = volume change over surface area, on a decimated copy of the
   surface) makes a squashed object bulge where the camera does not see, instead of
   flattening there too.
3. The rigid part is split off by a Kabsch fit of the template to the deformed world
   vertices, so ``poses[t]`` carries the global trajectory and ``vertices[t]`` (object
   frame) only the shape change, with one topology for every frame.

The zoom normalisation of eq. 2 (``rho`` = 0.65, ``L`` = 512) belongs to image-space
backends (a neural mesh-sequence model gets crops of a fixed object-to-frame ratio);
this backend works on back-projected depth, which needs no normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.progress import progress
from ovow.recon.geometry import backproject, kabsch, transform
from ovow.scene import Camera, Mesh, invert_se3


@dataclass(frozen=True)
class DeformConfig:
    """Defaults of the deformable tracker (all overridable)."""

    n_nodes: int = 200  #: graph nodes of the embedded deformation
    k_nodes: int = 6  #: nodes that move each vertex
    max_points: int = 3000  #: observed points per frame after subsampling
    outer_iterations: int = 6  #: correspondence updates per frame
    inner_iterations: int = 12  #: L-BFGS steps per correspondence set
    w_smooth: float = 4.0  #: weight of the node-graph Laplacian of the offsets
    w_temporal: float = 0.05  #: weight pulling node translations towards the constant-velocity prediction
    w_temporal_rotation: float = 1.0  #: the same for node rotations (rad^2; m^2 for translations)
    w_model_to_data: float = 0.5  #: weight of the visible-vertex -> observed-point term
    truncate: float = 0.02  #: correspondences farther than this (m) are ignored
    w_support: float = 1.0  #: weight keeping the resting contact patch on the support plane
    contact_band: float = 0.005  #: template vertices this close (m) to the support are its contact patch
    sink_band: float = 0.02  #: m; vertices this close to the support are kept from sinking below it
    min_points: int = 50  #: below this many observed points a frame keeps the previous shape
    #: weight of the volume kept near the template's, as the mean surface shift (m) that would make the
    #: change: the data term sees one side only, and with nothing holding the volume the unseen side of a
    #: squashed ball follows the flattened top instead of bulging out (it lost ~20 % more volume than the truth).
    #: 4 measured best of 0, 1, 4 (deformable suite seed 3, ball, Chamfer 0.87 -> 0.39 cm^2; a sponge 0.37 -> 0.34)
    w_volume: float = 4.0
    volume_faces: int = 400  #: triangles of the decimated surface the volume is measured on (speed)


@dataclass(frozen=True)
class DeformResult:
    """Output of :func:`track_deformable`.

    poses : (T, 4, 4) object-to-world rigid part per frame
    vertices : (T, V, 3) object-frame vertices per frame (topology = template faces)
    residual : (T,) median observed-point-to-surface distance (m); NaN where unobserved
    """

    poses: np.ndarray
    vertices: np.ndarray
    residual: np.ndarray


def _farthest_points(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of ``points`` (N, 3)."""
    n = min(n, len(points))
    rng = np.random.default_rng(seed)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = rng.integers(len(points))
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def _blend(tree, spacing: float, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices and normalised Gaussian weights (P, k) of the ``k`` nodes nearest each of ``points``."""
    dist, idx = tree.query(points, k=k)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    w = np.exp(-((dist / (1.5 * spacing)) ** 2))
    return idx, w / w.sum(axis=1, keepdims=True)


def _node_graph(vertices: np.ndarray, cfg: DeformConfig):
    """Node positions (N, 3), vertex->node indices and weights (V, k), node-node edges (E, 2), node tree and spacing."""
    from scipy.spatial import cKDTree

    nodes = vertices[_farthest_points(vertices, cfg.n_nodes)]
    tree = cKDTree(nodes)
    k = min(cfg.k_nodes, len(nodes))
    # influence radius: the spacing of the nodes, so neighbouring nodes blend smoothly
    spacing = np.median(tree.query(nodes, k=2)[0][:, 1]) if len(nodes) > 1 else 1.0
    idx, w = _blend(tree, spacing, vertices, k)
    kn = min(8, len(nodes))
    _, nbr = tree.query(nodes, k=kn)
    nbr = nbr.reshape(len(nodes), kn)
    edges = np.stack([np.repeat(np.arange(len(nodes)), kn - 1), nbr[:, 1:].ravel()], axis=1)
    return nodes, idx, w, edges, tree, spacing


def _coarse_surface(vertices: np.ndarray, faces: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A decimated copy (vertices, faces) of the surface, for a cheap volume (Open3D quadric decimation)."""
    import open3d as o3d

    if len(faces) <= n_faces:
        return vertices, faces
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    small = mesh.simplify_quadric_decimation(n_faces)
    return np.asarray(small.vertices, np.float64), np.asarray(small.triangles, np.int64)


def _volume(vertices, faces):
    """Signed enclosed volume of a closed triangle mesh (torch)."""
    tri = vertices[faces]
    return (tri[:, 0] * tri[:, 1].cross(tri[:, 2], dim=1)).sum() / 6.0


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def observed_points(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points of the valid depth pixels inside ``mask`` (H, W) bool."""
    points, _ = backproject(depth, K, mask)
    return transform(points, camera_to_world)


def _rodrigues(r):
    """(N, 3, 3) rotation matrices from (N, 3) axis-angle vectors (torch, differentiable at 0)."""
    import torch

    theta = torch.sqrt((r**2).sum(dim=1, keepdim=True) + 1e-18)[..., None]
    zero = torch.zeros_like(r[:, 0])
    kx, ky, kz = r[:, 0], r[:, 1], r[:, 2]
    Kmat = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=1).reshape(-1, 3, 3) / theta
    eye = torch.eye(3, dtype=r.dtype).expand_as(Kmat)
    return eye + torch.sin(theta) * Kmat + (1 - torch.cos(theta)) * (Kmat @ Kmat)


class _Graph:
    """Embedded deformation graph over the rest shape (world frame at the anchor)."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, cfg: DeformConfig):
        import torch

        nodes, nodes_idx, weights, edges, tree, spacing = _node_graph(rest, cfg)
        self.rest = torch.from_numpy(rest.copy())
        self.g = torch.from_numpy(nodes.copy())
        # x_v = sum_k w_vk (R_k (rest_v - g_k) + g_k + t_k) = (sum_k w_vk R_k) rest_v + sum_k w_vk (g_k + t_k - R_k g_k):
        # one blended affine map per vertex, built from a (V, k, 12) gather of the nodes' maps
        self.idx = torch.from_numpy(nodes_idx)
        self.w = torch.from_numpy(weights)
        self.e = torch.from_numpy(edges)
        self.faces = faces
        self.n_nodes = len(nodes)
        # the volume is measured on a decimated surface that the graph moves like the full one
        coarse, coarse_faces = _coarse_surface(rest, faces, cfg.volume_faces)
        c_idx, c_w = _blend(tree, spacing, coarse, nodes_idx.shape[1])
        self.coarse = (torch.from_numpy(c_idx), torch.from_numpy(c_w), torch.from_numpy(coarse))
        self.coarse_faces = torch.from_numpy(coarse_faces)
        self.volume0 = float(_volume(self.coarse[2], self.coarse_faces))
        tri = coarse[coarse_faces]
        self.area0 = float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() / 2.0)

    def volume_shift(self, coarse):
        """(V - V0) / A0: the mean surface shift (m) that makes the coarse surface's volume change.

        ``coarse`` are the deformed positions of the decimated surface's vertices.
        """
        return (_volume(coarse, self.coarse_faces) - self.volume0) / self.area0

    def subset(self, rows, coarse: bool = False):
        """Blend weights and rest positions of the vertices ``rows`` (S,), for :meth:`deform`.

        With ``coarse`` the decimated surface's vertices follow the rows (one deform call for both).
        """
        import torch

        idx, w, rest = self.idx[rows], self.w[rows], self.rest[rows]
        if not coarse:
            return idx, w, rest
        return tuple(torch.cat([a, b]) for a, b in zip((idx, w, rest), self.coarse))

    def deform(self, rot, trans, subset=None):
        """World vertices (all, or a :meth:`subset`) for node rotations (N, 3) axis-angle and translations (N, 3)."""
        import torch

        R = _rodrigues(rot)
        affine = torch.cat([R.reshape(-1, 9), self.g + trans - (R @ self.g[..., None])[..., 0]], dim=1)  # (N, 12)
        idx, w, rest = (self.idx, self.w, self.rest) if subset is None else subset
        blend = (w[..., None] * affine[idx]).sum(dim=1)  # (V, 12)
        return (blend[:, :9].reshape(-1, 3, 3) @ rest[..., None])[..., 0] + blend[:, 9:]

    def regulariser(self, rot, trans):
        """Sumner et al. 2007: each node's transform predicts its neighbours (stretch is penalised)."""
        R = _rodrigues(rot)
        j, k = self.e[:, 0], self.e[:, 1]
        pred = (R[j] @ (self.g[k] - self.g[j])[..., None])[..., 0] + self.g[j] + trans[j]
        return ((pred - self.g[k] - trans[k]) ** 2).sum(dim=1).mean()


def _fit_frame(graph, state, points, cam_center, cfg, support=None, contact=None):
    """Deform the graph from the predicted ``state`` (rot, trans) towards ``points`` (N, 3) world.

    Returns the new state, world vertices (V, 3) and the median point-to-surface residual.
    ``support`` is (normal (3,), offset) of the support plane; ``contact`` the indices of
    vertices that rest on it. Nothing may sink below the plane, and the resting patch
    stays on it: the unseen underside of an object lying on a table is known.
    """
    import torch
    from scipy.spatial import cKDTree

    rot = state[0].clone().requires_grad_(True)
    trans = state[1].clone().requires_grad_(True)
    prev_rot, prev_trans = state[0], state[1]
    pts_t = torch.from_numpy(points)
    pts_tree = cKDTree(points)
    if support is not None:
        n_sup = torch.tensor(support[0], dtype=torch.float64)
        d_sup = float(support[1])
    opt = torch.optim.LBFGS([rot, trans], max_iter=cfg.inner_iterations, line_search_fn="strong_wolfe")
    use_volume = cfg.w_volume > 0
    for _ in range(cfg.outer_iterations):
        with torch.no_grad():
            cur = graph.deform(rot, trans).numpy()
        normals = _vertex_normals(cur, graph.faces)
        # observed point -> nearest deformed vertex, point-to-plane along that vertex normal
        d_pv, vi = cKDTree(cur).query(points)
        keep = d_pv < cfg.truncate
        p_keep = pts_t[keep]
        n_keep = torch.from_numpy(normals[vi[keep]])
        # camera-facing vertex -> nearest observed point (the seen side must reach the data)
        facing = np.einsum("ij,ij->i", normals, cam_center - cur) > 0
        d_vp, pi = pts_tree.query(cur[facing])
        close = d_vp < cfg.truncate
        target_t = pts_t[torch.from_numpy(pi[close])]
        n_data = max(int(keep.sum()), 1)
        n_vis = max(int(close.sum()), 1)
        # only the vertices some term looks at are deformed inside the optimiser: the data terms'
        # correspondences, the contact patch, and those near the support (the only ones that can sink)
        used = [vi[keep], np.flatnonzero(facing)[close]]
        if support is not None:
            used += [np.asarray(contact, np.int64), np.flatnonzero(cur @ support[0] + support[1] < cfg.sink_band)]
        rows = np.unique(np.concatenate(used)) if sum(map(len, used)) else np.zeros(1, np.int64)
        at = lambda ids, rows=rows: torch.from_numpy(np.searchsorted(rows, np.asarray(ids, np.int64)))  # noqa: E731
        terms = dict(subset=graph.subset(torch.from_numpy(rows), coarse=use_volume), n_rows=len(rows), points=p_keep,
                     normals=n_keep, near=at(vi[keep]),
                     n_data=n_data, visible=at(np.flatnonzero(facing)[close]), targets=target_t, n_vis=n_vis,
                     contact=at(contact if contact is not None else []))

        def closure(terms=terms):
            opt.zero_grad()
            x = graph.deform(rot, trans, terms["subset"])
            if use_volume:  # the coarse surface rides at the end of the subset
                x, coarse = x[: terms["n_rows"]], x[terms["n_rows"] :]
            plane = ((terms["points"] - x[terms["near"]]) * terms["normals"]).sum(dim=1)
            loss = (plane**2).sum() / terms["n_data"]
            loss = loss + cfg.w_model_to_data * ((x[terms["visible"]] - terms["targets"]) ** 2).sum() / terms["n_vis"]
            loss = loss + cfg.w_smooth * graph.regulariser(rot, trans)
            if use_volume:
                loss = loss + cfg.w_volume * graph.volume_shift(coarse) ** 2
            loss = loss + cfg.w_temporal * (((trans - prev_trans) ** 2).sum()
                                            + cfg.w_temporal_rotation * ((rot - prev_rot) ** 2).sum()) / graph.n_nodes
            if support is not None:
                height = x @ n_sup + d_sup
                loss = loss + cfg.w_support * (torch.clamp(height, max=0.0) ** 2).sum() / len(graph.rest)
                if len(terms["contact"]):
                    loss = loss + cfg.w_support * (height[terms["contact"]] ** 2).mean()
            loss.backward()
            return loss

        opt.step(closure)
    with torch.no_grad():
        result = graph.deform(rot, trans).numpy()
    residual = float(np.median(cKDTree(result).query(points)[0]))
    return (rot.detach(), trans.detach()), result, residual


def track_deformable(
    seq,
    camera: Camera,
    masks: np.ndarray,
    template: Mesh,
    anchor: int,
    pose_anchor: np.ndarray,
    *,
    support=None,
    config: DeformConfig = DeformConfig(),
) -> DeformResult:
    """Track a deformable object through the video from its template at ``anchor``.

    Parameters
    ----------
    seq : ovow.io.sequence.Sequence with depth (metres)
    camera : ovow.Camera, (T) frames; world = the recon world
    masks : (T, H, W) bool, this instance's mask per frame
    template : watertight ovow.Mesh in the object frame, the shape at ``anchor``
    anchor : frame index where the template was built
    pose_anchor : (4, 4) object-to-world at ``anchor``
    support : ovow.Ground the object rests on, in the recon world, or None
    """
    T = len(seq)
    cfg = config
    if masks.shape[0] != T:
        raise ValueError(f"masks must be (T={T}, H, W), got {masks.shape}")
    import torch

    # the tensors are small (hundreds of nodes, a few thousand vertices): on a shared CPU every
    # op's hand-off to a second intra-op thread costs milliseconds, far more than the op itself
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _track(seq, camera, masks, template, anchor, pose_anchor, support, cfg)
    finally:
        torch.set_num_threads(threads)


def _track(seq, camera, masks, template, anchor, pose_anchor, support, cfg) -> DeformResult:
    import torch

    T = len(seq)
    verts0 = template.vertices
    world0 = verts0 @ pose_anchor[:3, :3].T + pose_anchor[:3, 3]
    graph = _Graph(world0, template.faces, cfg)
    rest_state = (torch.zeros((graph.n_nodes, 3), dtype=torch.float64),) * 2
    states = {anchor: rest_state}
    world = np.zeros((T, len(verts0), 3))
    world[anchor] = world0
    residual = np.full(T, np.nan)
    plane = contact = None
    if support is not None:
        plane = (np.asarray(support.normal, np.float64), float(support.offset))
        height0 = world0 @ plane[0] + plane[1]
        contact = np.flatnonzero(height0 < cfg.contact_band)
    rng = np.random.default_rng(0)
    order = list(range(anchor + 1, T)) + list(range(anchor - 1, -1, -1))
    for t in progress(order, "deformable tracking", total=len(order)):
        prev = t - 1 if t > anchor else t + 1
        frame = seq[t]
        c2w = camera.camera_to_world(t)
        pts = observed_points(frame.depth, masks[t], camera.K[t], c2w) if frame.depth is not None else np.zeros((0, 3))
        if len(pts) > cfg.max_points:
            pts = pts[rng.choice(len(pts), cfg.max_points, replace=False)]
        if len(pts) < cfg.min_points:
            states[t], world[t] = states[prev], world[prev]  # unobserved: hold the last shape (NaN residual)
            continue
        # constant-velocity prediction of the node translations, as in the rigid tracker
        before = prev - 1 if t > anchor else prev + 1
        guess = states[prev]
        if before in states:
            guess = (guess[0], 2 * guess[1] - states[before][1])
        states[t], world[t], residual[t] = _fit_frame(graph, guess, pts, c2w[:3, 3], cfg, plane, contact)
    poses = np.zeros((T, 4, 4))
    local = np.zeros_like(world)
    for t in range(T):
        poses[t] = pose_anchor if t == anchor else kabsch(verts0, world[t])
        inv = invert_se3(poses[t])
        local[t] = world[t] @ inv[:3, :3].T + inv[:3, 3]
    return DeformResult(poses, local, residual)
