"""Backends of the reconstruction stages: small Protocols and one dict registry.

Every stage has a classical CPU default that runs offline; a neural model (the ones the
paper composes) plugs in behind the same Protocol. The registry lists every backend,
installed or not, so ``ovow backends`` can say what exists and how to get it. Entries
point to ``"module:function"`` and are imported only when resolved, so listing them
never loads torch or open3d.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ovow.errors import MissingDependencyError, ReconstructionError

if TYPE_CHECKING:  # pragma: no cover - typing only
    from ovow.scene import Camera, Lighting, Mesh


class CameraEstimator(Protocol):
    """Per-frame intrinsics and extrinsics: ``(seq, *, static_mask_fn, config) -> Camera`` (or a
    :class:`~ovow.recon.camera.CameraResult`, which adds what the stage found)."""

    def __call__(self, seq, *, static_mask_fn=None, config=None) -> Camera: ...


class Segmenter(Protocol):
    """Scene decomposition: ``(seq, camera, config, *, labeller) -> list[Track]`` (labels + per-frame
    masks), or a :class:`~ovow.recon.segment.Decomposition`, which adds the support plane."""

    def __call__(self, seq, camera: Camera, config=None, *, labeller=None) -> list: ...


class Mesher(Protocol):
    """Watertight object mesh and its object-to-world pose at the anchor frame; ``others`` (T, H, W) bool
    holds the other instances' pixels (a mesher may distrust its mask along them, or ignore it)."""

    def __call__(
        self, seq, camera: Camera, masks: np.ndarray, anchor: int, *, support=None, poses_world=None, others=None,
        config=None
    ) -> tuple[Mesh, np.ndarray]: ...


class Tracker(Protocol):
    """Per-frame 6-DoF object-to-world poses (paper eq. 6-9); returns a ``TrackResult``."""

    def __call__(self, seq, camera: Camera, masks: np.ndarray, mesh: Mesh, anchor: int, pose_anchor, *, config=None): ...


class Labeller(Protocol):
    """Noun and description of one object from its pixels and points: ``-> (noun, description)``."""

    def __call__(self, colors: np.ndarray, points: np.ndarray, up: np.ndarray) -> tuple[str, str]: ...


class LightingEstimator(Protocol):
    """Environment lighting from the background pixels; ``up`` (3,) is the world's vertical when known."""

    def __call__(self, seq, camera: Camera, background_masks: np.ndarray | None, *, up=None) -> Lighting: ...


@dataclass(frozen=True)
class Backend:
    """One registered backend.

    stage : "camera" | "segment" | "mesh" | "track" | "label" | "lighting" | "depth"
    name : what ``--backend stage=name`` selects
    target : ``"module:function"`` implementing the stage's Protocol
    install : how to get it when it is not installed (empty for built-ins)
    neural : True for the foundation-model backends of the paper (GPU weights)
    summary : one line for ``ovow backends``
    """

    stage: str
    name: str
    target: str
    install: str
    neural: bool
    summary: str

    @property
    def installed(self) -> bool:
        """Whether the module behind ``target`` can be imported (checked without importing it)."""
        module = self.target.split(":")[0]
        try:
            return importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a missing parent package raises instead of returning None
            return False

    def load(self) -> Any:
        """The callable behind ``target``; raises with the install hint when it is missing."""
        module_name, _, attr = self.target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            if self.neural:
                raise ReconstructionError(f"the {self.stage} backend {self.name!r} is not installed: {self.install}"
                                          ) from exc
            raise MissingDependencyError(exc.name or module_name, f"the {self.stage} backend {self.name!r}") from exc
        try:
            return getattr(module, attr)
        except AttributeError as exc:
            raise ReconstructionError(
                f"backend {self.stage}={self.name}: {module_name} has no {attr!r}; reinstall it ({self.install})"
            ) from exc


# No ovow adapter for the paper's models ships yet; the hints say where each model lives and
# how an adapter plugs in, rather than naming a pip package that does not exist.
_PLUGIN = ("not packaged for ovow in this release (CUDA GPU + weights): wrap {repo} in a package named {module} "
           "exposing the stage's Protocol, or call ovow.recon.backends.register()")


def _hint(repo: str, target: str) -> str:
    return _PLUGIN.format(repo=repo, module=target.split(":")[0])

#: stage -> name -> Backend. The first entry of each stage is its default.
REGISTRY: dict[str, dict[str, Backend]] = {}


def register(backend: Backend) -> None:
    """Add (or replace) a backend; plugins call this at import time of their own package."""
    REGISTRY.setdefault(backend.stage, {})[backend.name] = backend


for _b in (
    Backend("camera", "odometry", "ovow.recon.camera:track_camera", "", False,
            "static camera detected, else Open3D RGB-D odometry on the background, keyframe-chained"),
    Backend("camera", "vggt", "ovow_vggt:estimate_camera", _hint("github.com/facebookresearch/vggt", "ovow_vggt"), True,
            "VGGT extrinsics, intrinsics and depth (the paper's scene geometry model)"),
    Backend("depth", "sensor", "ovow.recon.pipeline:sensor_depth", "", False,
            "depth from the RGB-D input as recorded"),
    Backend("depth", "vggt", "ovow_vggt:estimate_depth", _hint("github.com/facebookresearch/vggt", "ovow_vggt"), True,
            "monocular video depth for RGB-only input"),
    Backend("segment", "geometric", "ovow.recon.segment:decompose", "", False,
            "given masks, else RANSAC support planes + depth/crease/colour components + 3D Hungarian tracking"),
    Backend("segment", "sam3", "ovow_sam3:segment", _hint("github.com/facebookresearch/sam3", "ovow_sam3"), True,
            "SAM3 text-prompted video segmentation"),
    Backend("label", "shape-colour", "ovow.recon.labels:describe", "", False,
            "noun from shape and size, adjective from the dominant colour (e.g. red_box)"),
    Backend("label", "qwen3-vl", "ovow_qwen3vl:describe", _hint("github.com/QwenLM/Qwen3-VL", "ovow_qwen3vl"), True,
            "Qwen3-VL open-vocabulary naming and description"),
    Backend("mesh", "tsdf", "ovow.recon.mesh:reconstruct_mesh", "", False,
            "TSDF fusion (VoxelBlockGrid) + space carving + fill to support, watertight"),
    Backend("mesh", "hi3dgen", "ovow_hi3dgen:reconstruct_mesh",
            _hint("github.com/Stable-X/Hi3DGen (with FLUX.2 inpainting)", "ovow_hi3dgen"), True,
            "FLUX.2 amodal inpainting + Hi3DGen image-to-3D (canonical scale: needs ovow.recon.scale)"),
    Backend("mesh", "motion324", "ovow_motion324:reconstruct_mesh",
            _hint("the Motion324 model (paper ref. motion324)", "ovow_motion324"), True,
            "Motion324 topology-consistent mesh sequences for deformables"),
    Backend("track", "icp", "ovow.recon.track:track_instance", "", False,
            "mask-gated point-to-plane / coloured ICP, FPFH+RANSAC re-registration"),
    Backend("track", "foundationpose", "ovow_foundationpose:track_instance",
            _hint("github.com/NVlabs/FoundationPose", "ovow_foundationpose"), True, "FoundationPose render-and-compare tracking"),
    Backend("lighting", "background", "ovow.recon.lighting:estimate_lighting", "", False,
            "equirectangular environment map from the background pixels"),
):
    register(_b)


def default_backends() -> dict[str, str]:
    """stage -> name of the default (first registered) backend."""
    return {stage: next(iter(entries)) for stage, entries in REGISTRY.items()}


def get_backend(stage: str, name: str) -> Backend:
    """The registered backend, or an error listing what exists for that stage."""
    if stage not in REGISTRY:
        raise ReconstructionError(f"unknown stage {stage!r}; stages are {', '.join(REGISTRY)}")
    entries = REGISTRY[stage]
    if name not in entries:
        raise ReconstructionError(
            f"unknown {stage} backend {name!r}; choose one of {', '.join(entries)} (see `ovow backends`)"
        )
    return entries[name]


def parse_backend_options(items: list[str] | None) -> dict[str, str]:
    """``["segment=geometric", ...]`` (the CLI's ``--backend``) -> ``{"segment": "geometric"}``, checked."""
    chosen: dict[str, str] = {}
    for item in items or []:
        stage, sep, name = item.partition("=")
        if not sep or not stage or not name:
            raise ReconstructionError(f"--backend takes stage=name (e.g. segment=geometric), got {item!r}")
        get_backend(stage.strip(), name.strip())
        chosen[stage.strip()] = name.strip()
    return chosen


def list_backends() -> list[dict[str, Any]]:
    """Every registered backend as a row: stage, name, default, installed, neural, install, summary."""
    defaults = default_backends()
    return [
        {
            "stage": b.stage,
            "name": b.name,
            "default": defaults[b.stage] == b.name,
            "installed": b.installed,
            "neural": b.neural,
            "install": b.install,
            "summary": b.summary,
        }
        for entries in REGISTRY.values()
        for b in entries.values()
    ]
