"""``ovow bench``: run a method over a suite of scenes, score it, aggregate, write JSON and CSV.

Output folder layout (``out`` defaults to ``./bench_out``)::

    out/data/<scene>/                     generated RGB-D sequences with gt/ (shared by methods)
    out/<run>/scenes/<scene>.json         one result per scene (resume skips these)
    out/<run>/results.json                settings, per-scene results and the aggregate table
    out/<run>/scenes.csv                  one row per scene
    out/<run>/summary.csv                 one row per motion kind and "all"

``<run>`` is ``<suite>-<method>-<hash>`` (``data-<folder>-...`` for ``--data``); ``<hash>``
covers the method, the masks option, verification and the metric settings, so results of
different settings never mix, and a rerun with the same ones only scores what is missing
(or failed before).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
import os
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ovow.bench.methods import METHODS, scene_seed
from ovow.bench.metrics import METRICS, BenchError, MetricsConfig, evaluate
from ovow.errors import OvowError
from ovow.io.atomic import atomic_file
from ovow.progress import progress
from ovow.scene import Motion, Scene

log = logging.getLogger("ovow.bench")

#: columns the runner adds to the metrics: key -> (unit, higher is better, title).
#: valid: % of scenes whose reconstruction has objects, passes ``Scene.validate`` (watertight,
#: positive volume) and, with ``--verify``, the contact check of ``ovow.verify``; a scene the
#: method fails on counts as invalid. stable: % that ``ovow.verify`` finds stable (``--verify``).
#: time_per_frame_s: wall time of the method / frames. peak_mem_gb: peak resident memory of
#: the process while the method runs (sampled every 20 ms; CPU memory, there is no GPU here).
RUN_COLUMNS: dict[str, tuple[str, bool, str]] = {
    "valid": ("%", True, "Valid%"),
    "stable": ("%", True, "Stable%"),
    "time_per_frame_s": ("s", False, "s/frame"),
    "peak_mem_gb": ("GB", False, "MemGB"),
}


@dataclass(frozen=True)
class Suite:
    """A fixed set of generated scenes: scene k has seed k and motion ``motions[k % len]``."""

    name: str
    n_scenes: int
    motions: tuple[str, ...]
    n_frames: int
    size: int
    #: objects per scene, drawn per scene in this inclusive range (paper: 3-5)
    n_objects: tuple[int, int] = (3, 5)
    #: layouts cycled over the scenes (segmentation and assembly are only tested by the harder ones)
    layouts: tuple[str, ...] = ("spread",)
    #: cameras cycled over the scenes (a moving camera tests odometry)
    cameras: tuple[str, ...] = ("static",)
    #: soft objects cycled over deformable scenes (None: the scene draws one), so every kind is tested equally
    deformables: tuple[str, ...] | None = None

    def synth_config(self, seed: int, motion: str):
        """The :class:`~ovow.synth.SynthConfig` of scene ``seed``: layout and camera cycle with the seed."""
        from ovow.synth import SynthConfig

        return SynthConfig(
            seed=seed,
            motion=motion,
            n_frames=self.n_frames,
            size=self.size,
            n_objects=self.n_objects,
            layout=self.layouts[seed % len(self.layouts)],
            camera=self.cameras[(seed // len(self.layouts)) % len(self.cameras)],
            deformable=self.deformables[seed % len(self.deformables)] if motion == "deformable" and self.deformables else None,
        )


#: the default suites: OVOW-3D-Scene-Bench (120 static), OVOW-4D-Scene-Bench (120 rigid),
#: the deformable suite of issue 7 (10 scenes: static objects, a soft one and its rigid pusher),
#: and 10 small scenes for development
_LAYOUTS = ("spread", "touching", "stacked", "clutter")
SUITES: dict[str, Suite] = {
    "quick": Suite("quick", 10, ("static", "rigid"), n_frames=16, size=128),
    "3d": Suite("3d", 120, ("static",), n_frames=108, size=512, layouts=_LAYOUTS, cameras=("static", "arc")),
    "4d": Suite("4d", 120, ("rigid",), n_frames=108, size=512, layouts=_LAYOUTS, cameras=("static", "arc")),
    "deformable": Suite("deformable", 10, ("deformable",), n_frames=108, size=512, deformables=("ball", "slab", "sponge")),
}


@dataclass(frozen=True)
class BenchConfig:
    """What ``ovow bench`` runs; see :func:`run_bench`."""

    suite: str = "quick"
    method: str = "ovow"
    #: number of scenes (default: the suite's), seeds 0..n-1 unless ``seeds`` is given
    n_scenes: int | None = None
    #: explicit scene seeds (overrides ``n_scenes``)
    seeds: tuple[int, ...] | None = None
    #: a folder of sequences, each with a gt/ bundle, instead of generated scenes
    data: Path | None = None
    out: Path = Path("bench_out")
    #: "gt": methods may use the input's instance masks; "none": they must not
    masks: str = "gt"
    #: step each reconstruction in MuJoCo (``ovow.verify``) for the stability column
    verify: bool = False
    metrics: MetricsConfig = field(default_factory=MetricsConfig)


@dataclass(frozen=True)
class SceneJob:
    """One scene to score: a name, its motion kind, a sequence folder (maybe not yet generated)."""

    name: str
    motion: str
    path: Path
    seed: int | None = None  # generated scenes only
    suite: Suite | None = None


# --------------------------------------------------------------------------- scenes


def _motion_kind(gt: Scene) -> str:
    """The row of the table a scene belongs to: its most dynamic motion class."""
    kinds = {inst.motion for inst in gt.instances}
    for kind in (Motion.DEFORMABLE, Motion.RIGID):
        if kind in kinds:
            return kind.value
    return Motion.STATIC.value


def scene_jobs(config: BenchConfig) -> list[SceneJob]:
    """The scenes of this run, in order."""
    if config.data is not None:
        root = Path(config.data)
        if not root.is_dir():
            raise BenchError(f"--data {root} is not a folder; give a folder of sequences that each hold a gt/ bundle")
        folders = [root] if (root / "gt").is_dir() else sorted(p for p in root.iterdir() if (p / "gt").is_dir())
        if not folders:
            raise BenchError(f"no sequence with a gt/ bundle under {root}; generate some with `ovow synth -o DIR`")
        if config.n_scenes is not None:
            folders = folders[: config.n_scenes]
        return [SceneJob(p.name, "", p) for p in folders]
    if config.suite not in SUITES:
        raise BenchError(f"unknown suite {config.suite!r}; choose one of {', '.join(SUITES)}")
    suite = SUITES[config.suite]
    seeds = config.seeds if config.seeds is not None else tuple(range(config.n_scenes or suite.n_scenes))
    jobs = []
    for seed in seeds:
        motion = suite.motions[seed % len(suite.motions)]
        name = f"{suite.name}-{motion}-{seed:04d}"
        jobs.append(SceneJob(name, motion, Path(config.out) / "data" / name, seed, suite))
    return jobs


def _generate(job: SceneJob) -> Path:
    """Make the job's sequence folder with ``ovow.synth.generate`` unless it is there already."""
    if (job.path / "gt").is_dir():
        return job.path
    from ovow._mujoco import import_mujoco
    from ovow.synth import generate

    # pick the headless GL backend before anything imports mujoco without it (the settling
    # simulation does), or the renderer finds no OpenGL platform
    import_mujoco(render=True)
    return Path(generate(job.path, job.suite.synth_config(job.seed, job.motion)))


# --------------------------------------------------------------------------- measuring


class _PeakMemory:
    """Peak resident memory (GB) of this process while the block runs, sampled every 20 ms."""

    def __init__(self):
        self.peak_gb = float("nan")
        self._stop = threading.Event()

    @staticmethod
    def _rss() -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):  # not Linux: the lifetime peak is the best available
            import resource

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _watch(self):
        peak = self._rss()
        while not self._stop.wait(0.02):
            peak = max(peak, self._rss())
        self._peak = max(peak, self._rss())

    def __enter__(self):
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak_gb = self._peak / 2**30
        return False


def _verify(scene: Scene, record: dict) -> tuple[bool, bool | None]:
    """(stable, valid) from ``ovow.verify``; valid is None when the report has no such field.

    ``record`` gets the labels of the objects that moved or started out of contact
    (``verify_failed``) and how far each object moved (``verify_motion``: cm and degrees at
    most): which object failed, and how close the others came, which a scene's two booleans
    cannot say.
    """
    import ovow

    report = ovow.verify(scene)
    valid = getattr(report, "valid", None)
    objects = getattr(report, "objects", ())
    record["verify_failed"] = [o.label for o in objects if not (o.stable and o.valid)]
    record["verify_motion"] = {o.label: {"max_cm": 100.0 * o.max_displacement, "max_deg": o.max_rotation}
                               for o in objects if hasattr(o, "max_displacement")}
    return bool(report.stable), None if valid is None else bool(valid)


def score_scene(job: SceneJob, config: BenchConfig) -> dict:
    """Run the method on one scene and score it; failures are recorded, not raised."""
    record: dict = {"scene": job.name, "motion": job.motion, "method": config.method}
    stage = "generate"
    try:
        path = _generate(job) if job.suite is not None else job.path
        stage = "load ground truth"
        import ovow

        gt = ovow.load(path / "gt")
        record["motion"] = job.motion or _motion_kind(gt)
        record["n_frames"] = gt.n_frames
        stage = f"method {config.method}"
        start = time.perf_counter()
        with _PeakMemory() as memory:
            pred = METHODS[config.method](path, gt, seed=scene_seed(job.name), masks=config.masks)
        elapsed = time.perf_counter() - start
        stage = "metrics"
        start = time.perf_counter()
        record["objects"] = []  # per ground-truth object: which ones make the scene's means
        metrics = evaluate(gt, pred, config=config.metrics, video=_open_video(path), objects=record["objects"])
        # valid: at least one object, simulation-ready meshes (Scene.validate), and in
        # contact when verified in MuJoCo
        valid = bool(pred.instances) and not pred.validate()
        metrics["time_per_frame_s"] = elapsed / gt.n_frames
        metrics["peak_mem_gb"] = memory.peak_gb
        if config.verify:
            # a scene MuJoCo cannot build or step is unstable, not a lost result
            stable, in_contact = False, False
            if pred.instances:
                try:
                    stable, in_contact = _verify(pred, record)
                except OvowError as exc:
                    record["verify_error"] = f"{type(exc).__name__}: {exc}"
            metrics["stable"] = 100.0 * stable
            valid = valid and in_contact is not False
        metrics["valid"] = 100.0 * valid
        record.update(status="ok", metrics=metrics, eval_s=time.perf_counter() - start)
    except Exception as exc:  # one scene's failure must not stop the benchmark; it is recorded
        log.warning("scene %s failed in %s: %s: %s", job.name, stage, type(exc).__name__, exc)
        record.update(status="failed", stage=stage, error=f"{type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc(limit=8))
    return record


def _open_video(path: Path):
    """The input sequence (PL target), or None when it cannot be read."""
    try:
        from ovow.io.sequence import open_sequence

        return open_sequence(path)
    except (ImportError, OSError, ValueError) as exc:
        log.warning("cannot read the input frames of %s (%s); PL is scored against the ground truth", path, exc)
        return None


# --------------------------------------------------------------------------- aggregate


def _json_safe(value):
    """NaN -> None, recursively (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def columns() -> dict[str, tuple[str, bool, str]]:
    """Every column of the result tables: the metrics, then the runner's."""
    return {**METRICS, **RUN_COLUMNS}


def aggregate(records: list[dict]) -> list[dict]:
    """One row per motion kind (static, rigid, deformable, as present) plus "all".

    Each row has ``motion``, ``n`` (scored scenes), ``failed`` and the mean of every
    column over the scored scenes where it applies (None when it applies to none). The
    valid-scene rate also counts every scene the *method* failed on, as invalid.
    """
    kinds = [k.value for k in Motion if any(r.get("motion") == k.value for r in records)]
    rows = []
    for kind in [*kinds, "all"]:
        group = [r for r in records if kind == "all" or r.get("motion") == kind]
        ok = [r["metrics"] for r in group if r.get("status") == "ok"]
        row: dict = {"motion": kind, "n": len(ok), "failed": len(group) - len(ok)}
        for key in columns():
            values = [v for v in (m.get(key) for m in ok) if v is not None and math.isfinite(v)]
            if key == "valid":
                values += [0.0 for r in group if r.get("status") != "ok" and str(r.get("stage")).startswith("method")]
            row[key] = float(np.mean(values)) if values else None
        rows.append(row)
    return rows


def format_table(rows: list[dict], title: str = "", *, first: str = "motion") -> str:
    """The aggregate as a text table like the paper's Tab. 1/2 (columns that never apply left out).

    ``first`` names the field of the first column (``motion``, or ``method`` for a comparison).
    """
    keys = [k for k in columns() if any(row.get(k) is not None for row in rows)]
    head = [first.capitalize(), "N", "Fail"] + [f"{columns()[k][2]}{'↑' if columns()[k][1] else '↓'}" for k in keys]
    body = []
    for row in rows:
        cells = [str(row[first]), str(row["n"]), str(row["failed"])]
        for k in keys:
            v = row.get(k)
            cells.append("-" if v is None else (f"{v:.1f}" if abs(v) >= 100 else f"{v:.3f}"))
        body.append(cells)
    widths = [max(len(r[c]) for r in [head, *body]) for c in range(len(head))]
    fmt = "  ".join(f"{{:<{w}}}" if c == 0 else f"{{:>{w}}}" for c, w in enumerate(widths))
    lines = [title] if title else []
    lines += [fmt.format(*head), "-" * (sum(widths) + 2 * (len(widths) - 1))]
    lines += [fmt.format(*cells) for cells in body]
    return "\n".join(lines)


# --------------------------------------------------------------------------- run


@dataclass
class BenchResult:
    """What :func:`run_bench` produced: per-scene records, aggregate rows, and where they were written."""

    records: list[dict]
    rows: list[dict]
    folder: Path

    def table(self) -> str:
        return format_table(self.rows, title=f"ovow bench: {self.folder.name}")


def format_comparison(results: list[BenchResult]) -> str:
    """One row per method (its "all" row): every number beside its floor (issue 6)."""
    rows = [{**result.rows[-1], "method": result.records[0]["method"] if result.records else "?"} for result in results]
    return format_table(rows, title="all scenes, per method", first="method")


def settings_hash(config: BenchConfig) -> str:
    """8 hex digits identifying the settings that change results."""
    key = {"method": config.method, "masks": config.masks, "verify": config.verify,
           "metrics": dataclasses.asdict(config.metrics)}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]


def _write_json(path: Path, data) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(_json_safe(data), indent=2, sort_keys=False))


def _write_csv(path: Path, rows: list[dict], fields: list[str]) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in fields})


def run_bench(config: BenchConfig) -> BenchResult:
    """Score ``config.method`` on every scene of the suite (or ``config.data``), resuming earlier runs.

    A scene whose result file exists with status "ok" is not run again; a failed one is.
    """
    if config.method not in METHODS:
        raise BenchError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
    if config.masks not in ("gt", "none"):
        raise BenchError(f"--masks must be 'gt' or 'none', got {config.masks!r}")
    what = config.suite if config.data is None else f"data-{Path(config.data).resolve().name}"
    folder = Path(config.out) / f"{what}-{config.method}-{settings_hash(config)}"
    jobs = scene_jobs(config)
    records = []
    for job in progress(jobs, desc=f"bench {config.method}"):
        path = folder / "scenes" / f"{job.name}.json"
        if path.is_file():
            previous = json.loads(path.read_text())
            if previous.get("status") == "ok":
                records.append(previous)
                continue
        record = score_scene(job, config)
        _write_json(path, record)
        records.append(json.loads(json.dumps(_json_safe(record))))
    rows = aggregate(records)
    keys = list(columns())
    _write_json(folder / "results.json", {"settings": _json_safe(dataclasses.asdict(config) | {"out": str(config.out),
                "data": None if config.data is None else str(config.data)}), "summary": rows, "scenes": records})
    flat = [{"scene": r["scene"], "motion": r["motion"], "status": r["status"], "error": r.get("error", ""),
             **(r.get("metrics") or {})} for r in records]
    _write_csv(folder / "scenes.csv", flat, ["scene", "motion", "status", *keys, "error"])
    _write_csv(folder / "summary.csv", rows, ["motion", "n", "failed", *keys])
    return BenchResult(records, rows, folder)
