"""``ovow demo``: the whole job on a generated scene, in a few minutes on a laptop CPU.

1. ``ovow synth``: a small RGB-D video of objects on a table, one of them moving, with
   exact ground truth (``DIR/input/gt``);
2. ``ovow recon`` **without** the ground-truth masks: segmentation, meshes, tracking,
   motion classes, lighting, then physics assembly;
3. ``ovow verify``: MuJoCo stepped for two seconds from frame 0;
4. ``ovow export --format all``: MJCF, URDF and USD in ``DIR/export``;
5. ``ovow preview``: the reconstruction rendered from the input cameras next to the
   input frames (``DIR/preview.png``);
6. the paper's metrics against the ground truth.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from ovow.errors import OvowError
from ovow.progress import stage


@dataclass(frozen=True)
class DemoConfig:
    """Sizes chosen to finish well under three minutes on two cores."""

    seed: int = 7
    motion: str = "rigid"
    n_frames: int = 36
    size: int = 256
    n_objects: int = 4
    layout: str = "spread"


@dataclass(frozen=True)
class DemoResult:
    folder: Path
    scene: Path
    exports: dict
    preview: Path
    metrics: dict
    stable: bool
    seconds: dict

    def summary(self) -> str:
        m = self.metrics
        lines = [
            f"ovow demo: done in {sum(self.seconds.values()):.0f} s ({', '.join(f'{k} {v:.1f} s' for k, v in self.seconds.items())})",
            f"  input video + ground truth : {self.folder / 'input'}",
            f"  reconstructed scene        : {self.scene}",
            *(f"  {fmt.upper():<27}: {path}" for fmt, path in self.exports.items()),
            f"  preview                    : {self.preview}",
            f"  MuJoCo, 2 s from frame 0   : {'stable' if self.stable else 'NOT stable'}",
            "  against the ground truth   : "
            + ", ".join(
                f"{name} {m[key]:.3f}"
                for key, name in (
                    ("scene_iou_aabb", "Scene-IoU AABB"),
                    ("scene_iou_obb", "OBB"),
                    ("object_iou", "Object-IoU"),
                    ("fscore_1cm", "F@1cm"),
                )
                if key in m and m[key] == m[key]
            ),
        ]
        pose = [
            f"{name} {m[key]:.2f} {unit}"
            for key, name, unit in (
                ("chamfer_l2", "Chamfer-L2", "cm^2"),
                ("trans_err_cm", "translation error", "cm"),
                ("rot_err_deg", "rotation error", "deg"),
                ("motion_acc", "motion-class accuracy", ""),
                ("count_err", "object-count error", ""),
            )
            if key in m and m[key] == m[key]
        ]
        if pose:
            lines.append("                               " + ", ".join(p.strip() for p in pose))
        return "\n".join(lines)


def run_demo(out: str | Path, config: DemoConfig | None = None) -> DemoResult:
    """Run the demo into the new folder ``out`` (refuses a non-empty one)."""
    import ovow
    from ovow.bench.metrics import evaluate
    from ovow.export import MAIN_FILE, export
    from ovow.export.collision import scene_hulls
    from ovow.io.sequence import open_sequence
    from ovow.preview import preview
    from ovow.synth import SynthConfig, generate

    config = config or DemoConfig()
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise OvowError(f"demo output folder {out} exists and is not empty; remove it or pass another -o")
    seconds: dict[str, float] = {}

    def timed(name, fn):
        with stage(f"demo: {name}"):
            t0 = time.perf_counter()
            result = fn()
            seconds[name] = time.perf_counter() - t0
        return result

    synth = SynthConfig(
        seed=config.seed,
        motion=config.motion,
        n_frames=config.n_frames,
        size=config.size,
        n_objects=config.n_objects,
        layout=config.layout,
    )
    video = timed("synth", lambda: generate(out / "input", synth))
    gt = ovow.load(video / "gt")
    # the ground-truth masks are left out: the demo shows ovow's own segmentation
    sequence = open_sequence(video, masks=False)
    scene = timed("recon", lambda: ovow.reconstruct(sequence))
    scene.save(out / "scene")
    # one convex decomposition serves the verifier, the three exporters and the preview
    hulls = timed("collision hulls", lambda: scene_hulls(scene, "default"))
    report = timed("verify", lambda: ovow.verify(scene, hulls=hulls))
    (out / "stability.json").write_text(report.to_json() + "\n")
    exported = timed("export", lambda: export(scene, out / "export", "all", hulls=hulls))
    picture = timed("preview", lambda: preview(scene, out / "preview.png", sequence=sequence, n_frames=4, hulls=hulls))
    metrics = timed("metrics", lambda: evaluate(gt, scene, video=sequence))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    exports = {fmt: out / "export" / MAIN_FILE[fmt] for fmt in exported["format"]}
    return DemoResult(out, out / "scene", exports, picture, metrics, bool(report.stable), seconds)
