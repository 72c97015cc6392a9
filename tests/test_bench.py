"""ovow bench: the methods (gt-noise, hull-baseline), the runner (results, resume, failures) and the CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from ovow.bench import methods as bench_methods
from ovow.bench.methods import gt_noise, hull_baseline, without_masks
from ovow.bench.metrics import evaluate
from ovow.bench.runner import BenchConfig, aggregate, format_table, run_bench, scene_jobs
from ovow.errors import InputError
from ovow.scene import Motion
from ovow.synth.toy import toy_scene


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """Two tiny generated RGB-D sequences with ground truth: one static, one rigid."""
    from ovow._mujoco import import_mujoco
    from ovow.synth import SynthConfig, generate

    import_mujoco(render=True)
    root = tmp_path_factory.mktemp("data")
    for seed, motion in ((0, "static"), (1, "rigid")):
        generate(root / f"{motion}-{seed}", SynthConfig(seed=seed, motion=motion, n_frames=6, size=128, n_objects=3))
    return root


# --------------------------------------------------------------------------- methods


def test_gt_noise_is_seeded_and_keeps_static_objects_static():
    gt = toy_scene(n_frames=6, motion="rigid", n_objects=3, seed=0)
    a, b, c = gt_noise(gt, seed=1), gt_noise(gt, seed=1), gt_noise(gt, seed=2)
    for x, y in zip(a.instances, b.instances):
        assert np.array_equal(x.poses, y.poses) and np.array_equal(x.mesh.vertices, y.mesh.vertices)
    assert not np.array_equal(a.instances[0].poses, c.instances[0].poses)
    assert [i.motion for i in a.instances] == [i.motion for i in gt.instances]
    static = [i for i in a.instances if i.motion == Motion.STATIC]
    assert static and all(np.array_equal(i.poses, np.repeat(i.poses[:1], 6, axis=0)) for i in static)
    # about 1 cm of translation noise; meshes scaled by 0.95 - 1.05
    offsets = [np.linalg.norm(x.poses[:, :3, 3] - g.poses[:, :3, 3], axis=1).mean() for x, g in zip(a.instances, gt.instances)]
    assert 0.001 < np.mean(offsets) < 0.03
    ratios = [np.ptp(x.mesh.vertices, axis=0) / np.ptp(g.mesh.vertices, axis=0) for x, g in zip(a.instances, gt.instances)]
    assert 0.95 <= np.min(ratios) and np.max(ratios) <= 1.05
    m = evaluate(gt, a)
    assert 0.3 < m["scene_iou_aabb"] < 1.0 and m["motion_acc"] == 1.0 and m["count_err"] == 0.0


def test_hull_baseline_reconstructs_a_generated_sequence(sequences):
    import ovow

    path = sequences / "rigid-1"
    gt = ovow.load(path / "gt")
    pred = hull_baseline(path)
    assert pred.n_frames == gt.n_frames and len(pred.instances) >= 1
    assert not pred.validate()  # convex hulls: watertight, positive volume
    m = evaluate(gt, pred, video=ovow.open_sequence(path))
    assert m["scene_iou_aabb"] > 0.3 and m["object_iou"] > 0.1
    with pytest.raises(InputError, match="masks"):
        hull_baseline(path, masks="none")


def test_without_masks_hides_the_masks(sequences):
    import ovow

    seq = ovow.open_sequence(sequences / "static-0")
    bare = without_masks(seq)
    assert seq.has_masks and not bare.has_masks and len(bare) == len(seq)
    assert bare[2].mask is None and np.array_equal(bare[2].color, seq[2].color)


# --------------------------------------------------------------------------- runner


def test_run_bench_writes_results_and_resumes(sequences, tmp_path, monkeypatch):
    config = BenchConfig(method="gt-noise", data=sequences, out=tmp_path)
    result = run_bench(config)
    assert [r["status"] for r in result.records] == ["ok", "ok"]
    assert {r["motion"] for r in result.records} == {"static", "rigid"}
    saved = json.loads((result.folder / "results.json").read_text())
    assert [row["motion"] for row in saved["summary"]] == ["static", "rigid", "all"]
    assert saved["summary"][-1]["n"] == 2 and 0.0 < saved["summary"][-1]["scene_iou_aabb"] <= 1.0
    with open(result.folder / "scenes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["scene"] for r in rows] == ["rigid-1", "static-0"] and float(rows[0]["object_iou"]) > 0
    assert "IoU-AABB" in result.table() and "all" in result.table()

    # a rerun scores nothing again: the method is never called
    def boom(*args, **kwargs):
        raise AssertionError("a finished scene was run again")

    monkeypatch.setitem(bench_methods.METHODS, "gt-noise", boom)
    again = run_bench(config)
    assert [r["status"] for r in again.records] == ["ok", "ok"]
    assert again.rows == result.rows


def test_a_failing_scene_is_recorded_and_the_run_goes_on(sequences, tmp_path, monkeypatch):
    real = bench_methods.METHODS["gt-noise"]

    def flaky(path, gt, **kwargs):
        if path.name.startswith("rigid"):
            raise RuntimeError("tracker lost the object")
        return real(path, gt, **kwargs)

    monkeypatch.setitem(bench_methods.METHODS, "gt-noise", flaky)
    result = run_bench(BenchConfig(method="gt-noise", data=sequences, out=tmp_path))
    failed = [r for r in result.records if r["status"] == "failed"]
    assert len(failed) == 1 and "tracker lost the object" in failed[0]["error"]
    assert result.rows[-1]["n"] == 1 and result.rows[-1]["failed"] == 1
    assert result.rows[-1]["valid"] == 50.0  # the scene the method failed on is not a valid scene
    # fixed: the failed scene is retried, the finished one kept
    monkeypatch.setitem(bench_methods.METHODS, "gt-noise", real)
    assert [r["status"] for r in run_bench(BenchConfig(method="gt-noise", data=sequences, out=tmp_path)).records] == [
        "ok", "ok",
    ]


def test_verify_adds_stability_and_survives_a_mujoco_failure(sequences, tmp_path, monkeypatch):
    import ovow
    from ovow.errors import SimulationError

    result = run_bench(BenchConfig(method="gt-noise", data=sequences, out=tmp_path, n_scenes=1, verify=True))
    record = result.records[0]
    assert record["status"] == "ok" and record["metrics"]["stable"] in (0.0, 100.0)
    assert isinstance(record["verify_failed"], list)
    assert set(record["verify_motion"]) == {o["match"] for o in record["objects"] if o["match"]}
    assert all(m["max_cm"] >= 0 for m in record["verify_motion"].values())
    assert (record["verify_failed"] == []) == (record["metrics"]["stable"] == 100.0 and record["metrics"]["valid"] == 100.0)

    first = []

    def one_tips(scene, **kwargs):  # the record names the object that failed, not only the scene
        from types import SimpleNamespace

        first.append(scene.instances[0].label)
        objects = [SimpleNamespace(label=i.label, stable=k > 0, valid=True) for k, i in enumerate(scene.instances)]
        return SimpleNamespace(stable=False, valid=True, objects=objects)

    monkeypatch.setattr(ovow, "verify", one_tips)
    result = run_bench(BenchConfig(method="gt-noise", data=sequences, out=tmp_path / "a", n_scenes=1, verify=True))
    record = result.records[0]
    assert record["metrics"]["stable"] == 0.0 and record["verify_failed"] == first

    def broken(scene, **kwargs):
        raise SimulationError("MuJoCo rejected the model")

    monkeypatch.setattr(ovow, "verify", broken)
    result = run_bench(BenchConfig(method="gt-noise", data=sequences, out=tmp_path / "b", n_scenes=1, verify=True))
    record = result.records[0]
    assert record["status"] == "ok" and record["metrics"]["stable"] == 0.0 and record["metrics"]["valid"] == 0.0
    assert "rejected" in record["verify_error"] and record["metrics"]["scene_iou_aabb"] > 0


def test_cli_bench_prints_the_table(sequences, tmp_path, capsys):
    from ovow.cli import main

    argv = ["bench", "--data", str(sequences), "--method", "gt-noise,hull-baseline", "--out", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "IoU-AABB" in out and "Obj-IoU" in out and "results:" in out
    # the floor beside the method: one comparison row per method
    comparison = out.split("per method")[1]
    assert "gt-noise" in comparison and "hull-baseline" in comparison
    assert len(list((tmp_path).glob("data-*-hull-baseline-*/scenes/*.json"))) == 2
    assert main(["bench", "--data", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2


def test_suites_and_seeds(tmp_path):
    from ovow.cli import _parse_seeds

    jobs = scene_jobs(BenchConfig(suite="quick", out=tmp_path))
    assert len(jobs) == 10 and [j.motion for j in jobs[:2]] == ["static", "rigid"]
    assert len(scene_jobs(BenchConfig(suite="4d", out=tmp_path))) == 120
    assert all(j.motion == "static" for j in scene_jobs(BenchConfig(suite="3d", out=tmp_path)))
    picked = scene_jobs(BenchConfig(suite="4d", seeds=_parse_seeds("5:8"), out=tmp_path))
    assert [j.seed for j in picked] == [5, 6, 7] and picked[0].name == "4d-rigid-0005"
    assert _parse_seeds("1,4") == (1, 4)


def test_table_leaves_out_metrics_that_never_apply():
    records = [
        {"scene": "a", "motion": "static", "status": "ok", "metrics": {"scene_iou_aabb": 0.5, "rot_err_deg": None}},
        {"scene": "b", "motion": "static", "status": "failed", "error": "x"},
    ]
    rows = aggregate(records)
    assert rows[0]["n"] == 1 and rows[0]["failed"] == 1 and rows[0]["scene_iou_aabb"] == 0.5
    table = format_table(rows)
    assert "IoU-AABB" in table and "Rot" not in table


@pytest.mark.slow
def test_quick_suite_with_gt_noise(tmp_path):
    """The issue's "done when": ``ovow bench --suite quick --method gt-noise`` prints the table."""
    result = run_bench(BenchConfig(suite="quick", method="gt-noise", out=tmp_path))
    assert all(r["status"] == "ok" for r in result.records) and result.rows[-1]["n"] == 10
    assert 0.3 < result.rows[-1]["scene_iou_aabb"] < 1.0
