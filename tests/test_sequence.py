"""Input readers: RGB-D folders, TUM, video, image folders, single images, in-memory arrays."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from ovow.errors import InputError
from ovow.io.inspect import describe_sequence
from ovow.io.sequence import ArraySequence, Frame, Sequence, open_sequence, parse_frames, parse_intrinsics

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL = SHARED / "data" / "real-tabletop"
K_TEXT = "500 0 31.5\n0 510 23.5\n0 0 1\n"
H, W = 48, 64


def _color(t: int) -> np.ndarray:
    """(H, W, 3) uint8 frame whose pixels encode the frame index (exact through PNG)."""
    rng = np.random.default_rng(t)
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def _depth_mm(t: int) -> np.ndarray:
    depth = np.full((H, W), 800 + 10 * t, np.uint16)
    depth[:4, :4] = 0  # no reading
    return depth


def _write(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def make_rgbd(root: Path, n: int = 4, *, masks: bool = False, cam_k: bool = True, meta: dict | None = None) -> Path:
    for t in range(n):
        _write(root / "rgb" / f"{t:06d}.png", _color(t)[:, :, ::-1])
        _write(root / "depth" / f"{t:06d}.png", _depth_mm(t))
        if masks:
            mask = np.zeros((H, W), np.uint8)
            mask[10:20, 10:30] = 1
            mask[30:40, 5:15] = 2 + t % 2
            _write(root / "masks" / f"{t:06d}.png", mask)
    if cam_k:
        (root / "cam_K.txt").write_text(K_TEXT)
    if meta is not None:
        (root / "meta.json").write_text(json.dumps(meta))
    return root


def make_tum(root: Path, n: int = 5, *, skew: float = 0.005) -> Path:
    rgb_lines, depth_lines = ["# colour images", "# timestamp filename"], ["# depth maps"]
    for t in range(n):
        ts = 1305031102.0 + t / 30.0
        _write(root / "rgb" / f"{ts:.6f}.png", _color(t)[:, :, ::-1])
        _write(root / "depth" / f"{ts + skew:.6f}.png", (_depth_mm(t) * 5).astype(np.uint16))
        rgb_lines.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        depth_lines.append(f"{ts + skew:.6f} depth/{ts + skew:.6f}.png")
    # a colour frame 0.5 s after the last depth: it has no partner and is dropped
    late = 1305031102.0 + n / 30.0 + 0.5
    _write(root / "rgb" / f"{late:.6f}.png", _color(99)[:, :, ::-1])
    rgb_lines.append(f"{late:.6f} rgb/{late:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    return root


# --------------------------------------------------------------------------- RGB-D folder


def test_rgbd_dir_reads_frames_exactly(tmp_path):
    seq = open_sequence(make_rgbd(tmp_path / "seq", 4, meta={"fps": 15}))
    assert isinstance(seq, Sequence) and seq.kind == "rgbd-dir"
    assert (len(seq), seq.width, seq.height, seq.fps) == (4, W, H, 15.0)
    assert seq.has_depth and not seq.has_masks
    np.testing.assert_allclose(seq.K, [[500, 0, 31.5], [0, 510, 23.5], [0, 0, 1]])
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for t, f in enumerate(frames):
        assert isinstance(f, Frame) and f.color.dtype == np.uint8 and f.depth.dtype == np.float32
        np.testing.assert_array_equal(f.color, _color(t))
        np.testing.assert_allclose(f.depth, _depth_mm(t) * 0.001, rtol=1e-6)
        assert f.depth[0, 0] == 0.0 and f.mask is None
        assert f.timestamp == pytest.approx(t / 15)
    assert seq[-1].index == 3
    with pytest.raises(IndexError):
        seq[4]


def test_rgbd_options_depth_scale_intrinsics_masks_frames(tmp_path):
    root = make_rgbd(tmp_path / "seq", 6, masks=True, meta={"depth_scale": 0.002})
    seq = open_sequence(root)
    assert seq.has_masks
    np.testing.assert_allclose(seq[0].depth[10, 10], 0.8 * 2, rtol=1e-6)  # meta.json depth_scale
    assert set(np.unique(seq[1].mask)) == {0, 1, 3} and seq[1].mask.dtype == np.int32
    over = open_sequence(root, depth_scale=0.0005, intrinsics="100,101,30,20", frames="1:6:2")
    assert [f.index for f in over] == [0, 1, 2] and len(over) == 3
    np.testing.assert_allclose(over[0].depth[10, 10], 0.81 * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(over[1].color, _color(3))
    assert over[1].timestamp == pytest.approx(3 / 30)
    np.testing.assert_allclose(over.K, [[100, 0, 30], [0, 101, 20], [0, 0, 1]])
    # masks from another folder replace seq/masks
    alt = tmp_path / "alt"
    for t in range(6):
        _write(alt / f"{t:06d}.png", np.full((H, W), 7, np.uint16))
    assert np.unique(open_sequence(root, masks=alt)[2].mask).tolist() == [7]
    assert len(open_sequence(root, frames=slice(None, None, -1))) == 6


def test_missing_cam_k_says_how_to_pass_intrinsics(tmp_path):
    root = make_rgbd(tmp_path / "seq", 2, cam_k=False)
    with pytest.raises(InputError, match=r"cam_K\.txt is missing.*--intrinsics fx,fy,cx,cy"):
        open_sequence(root)
    (tmp_path / "K.txt").write_text(K_TEXT)
    assert open_sequence(root, intrinsics=tmp_path / "K.txt").K[1, 1] == 510
    assert open_sequence(root, intrinsics=np.diag([300.0, 300.0, 1.0])).K[0, 0] == 300


def test_count_mismatch_names_counts_and_file(tmp_path):
    root = make_rgbd(tmp_path / "seq", 3)
    (root / "depth" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"3 colour frames but 2 depth files.*000002\.png"):
        open_sequence(root)
    # same count but shifted names: a gap, not another naming scheme
    os.replace(root / "depth" / "000000.png", root / "depth" / "000003.png")
    (root / "depth" / "000002.png").write_bytes((root / "depth" / "000001.png").read_bytes())
    with pytest.raises(InputError, match=r"colour frame 000000\.png has no depth file"):
        open_sequence(root)
    # another naming scheme altogether pairs in order
    for t, p in enumerate(sorted((root / "depth").iterdir())):
        os.replace(p, root / "depth" / f"d{t}.png")
    assert len(open_sequence(root)) == 3
    make_rgbd(tmp_path / "m", 3, masks=True)
    (tmp_path / "m" / "masks" / "000000.png").unlink()
    with pytest.raises(InputError, match=r"3 colour frames but 2 mask files.*000000\.png"):
        open_sequence(tmp_path / "m")


def test_size_mismatch_names_sizes_and_file(tmp_path):
    root = make_rgbd(tmp_path / "seq", 3)
    _write(root / "depth" / "000000.png", np.zeros((H // 2, W // 2), np.uint16))
    with pytest.raises(InputError, match=r"depth frame .*000000\.png is 32x24 but the colour frames are 64x48"):
        open_sequence(root)
    root = make_rgbd(tmp_path / "later", 3)
    _write(root / "rgb" / "000002.png", np.zeros((H, W + 2, 3), np.uint8))
    seq = open_sequence(root)  # later frames are checked when read
    with pytest.raises(InputError, match=r"colour frame .*000002\.png is 66x48"):
        seq[2]


def test_8bit_depth_is_refused_with_the_reason(tmp_path):
    root = make_rgbd(tmp_path / "seq", 2)
    _write(root / "depth" / "000000.png", np.full((H, W), 80, np.uint8))
    with pytest.raises(InputError, match=r"000000\.png is 8-bit; depth must be a 16-bit PNG in millimetres"):
        open_sequence(root)


def test_unreadable_frames_are_named(tmp_path):
    root = make_rgbd(tmp_path / "seq", 3)
    (root / "rgb" / "000001.png").write_bytes(b"not a png at all")
    seq = open_sequence(root)
    with pytest.raises(InputError, match=r"cannot read frame .*rgb/000001\.png"):
        seq[1]
    (root / "depth" / "000002.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(InputError, match=r"cannot read depth frame .*depth/000002\.png"):
        seq[2]


def test_empty_folders_say_what_was_expected(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"holds no frames: expected an RGB-D folder \(rgb/ depth/ cam_K\.txt\)"):
        open_sequence(tmp_path / "empty")
    (tmp_path / "seq" / "rgb").mkdir(parents=True)
    with pytest.raises(InputError, match=r"rgb holds no colour frames \(expected 000000\.png"):
        open_sequence(tmp_path / "seq")
    root = make_rgbd(tmp_path / "nodepth", 2)
    for p in (root / "depth").iterdir():
        p.unlink()
    with pytest.raises(InputError, match=r"depth holds no depth frames"):
        open_sequence(root)
    with pytest.raises(InputError, match=r"does not exist"):
        open_sequence(tmp_path / "nowhere")
    (tmp_path / "empty" / "scene.json").write_text("{}")
    with pytest.raises(InputError, match=r"is a scene bundle, not an input sequence; read it with ovow\.load"):
        open_sequence(tmp_path / "empty")


def test_float_depth_non_finite_becomes_zero(tmp_path):
    root = make_rgbd(tmp_path / "seq", 1)
    (root / "depth" / "000000.png").unlink()
    depth = np.full((H, W), 1.25, np.float32)
    depth[0, :5] = np.nan
    depth[1, :3] = np.inf
    depth[2, :2] = -1.0
    _write(root / "depth" / "000000.tiff", depth)
    got = open_sequence(root)[0].depth
    assert np.isfinite(got).all() and got.dtype == np.float32
    assert (got[0, :5] == 0).all() and (got[1, :3] == 0).all() and (got[2, :2] == 0).all()
    assert got[10, 10] == pytest.approx(1.25)  # float depth is metres already


def test_bad_options_are_input_errors(tmp_path):
    root = make_rgbd(tmp_path / "seq", 3)
    for bad in ("1,2,3", "fx,fy,cx,cy", tmp_path / "missing_K.txt", np.eye(4)):
        with pytest.raises(InputError):
            open_sequence(root, intrinsics=bad)
    with pytest.raises(InputError, match="not a pinhole K"):
        parse_intrinsics("-5,5,1,1")
    (root / "cam_K.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"cam_K\.txt holds 3 numbers; it must hold 9"):
        open_sequence(root)
    (root / "cam_K.txt").write_text(K_TEXT)
    for frames in ("a:b", "5", "::0"):
        with pytest.raises(InputError, match="a:b:step"):
            parse_frames(frames)
    with pytest.raises(InputError, match="selects no frames of the 3"):
        open_sequence(root, frames="10:")
    with pytest.raises(InputError, match="depth_scale"):
        open_sequence(root, depth_scale=0)
    (root / "meta.json").write_text("{broken")
    with pytest.raises(InputError, match=r"meta\.json is not valid JSON"):
        open_sequence(root)
    (root / "meta.json").write_text('{"fps": -3}')
    with pytest.raises(InputError, match="fps must be a positive number"):
        open_sequence(root)


# --------------------------------------------------------------------------- TUM


def test_tum_associates_nearest_depth_and_drops_unmatched(tmp_path):
    root = make_tum(tmp_path / "tum", 5)
    with pytest.raises(InputError, match=r"TUM RGB-D.*--intrinsics.*fr1: --intrinsics 517\.3,516\.5,318\.6,255\.3"):
        open_sequence(root)
    seq = open_sequence(root, intrinsics="517.3,516.5,318.6,255.3")
    assert seq.kind == "tum" and len(seq) == 5
    assert any("dropped 1 of 6" in note for note in seq.notes)
    assert seq.fps == pytest.approx(30.0, rel=1e-3)
    for t in (0, 4):
        f = seq[t]
        np.testing.assert_array_equal(f.color, _color(t))
        # factor 5000: raw = 5 * mm
        np.testing.assert_allclose(f.depth, _depth_mm(t) * 0.001, rtol=1e-6)
        assert f.timestamp == pytest.approx(t / 30.0, abs=1e-5)
    assert open_sequence(root, intrinsics="1,1,0,0", depth_scale=1e-4)[0].depth[10, 10] == pytest.approx(0.4)


def test_tum_errors(tmp_path):
    root = make_tum(tmp_path / "far", 3, skew=0.5)  # every depth frame is 0.5 s off
    with pytest.raises(InputError, match="no colour frame .* within 0.02 s"):
        open_sequence(root, intrinsics="1,1,0,0")
    root = make_tum(tmp_path / "bad", 2)
    (root / "depth.txt").write_text("# nothing here\n")
    with pytest.raises(InputError, match=r"depth\.txt lists no frames"):
        open_sequence(root, intrinsics="1,1,0,0")
    (root / "depth.txt").write_text("notanumber depth/x.png\n")
    with pytest.raises(InputError, match=r"depth\.txt line 1: expected 'timestamp filename'"):
        open_sequence(root, intrinsics="1,1,0,0")


# --------------------------------------------------------------------------- video, images


def _gray(t: int) -> np.ndarray:
    return np.full((H, W, 3), 20 + 30 * t, np.uint8)


@pytest.mark.parametrize(("name", "codec", "seek_min"), [("clip.mp4", "mp4v", 30), ("clip.avi", "MJPG", 0)])
def test_video_is_read_lazily_in_any_order(tmp_path, monkeypatch, name, codec, seek_min):
    monkeypatch.setattr("ovow.io.sequence.VIDEO_SEEK_MIN", seek_min)  # 0: every forward jump seeks
    path = tmp_path / name
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), 24, (W, H))
    for t in range(7):
        writer.write(_gray(t))
    writer.release()
    seq = open_sequence(path)
    assert (seq.kind, len(seq), seq.width, seq.height, seq.fps) == ("video", 7, W, H, 24.0)
    assert seq.K is None and not seq.has_depth
    for t in (5, 2, 3, 6, 0):  # backwards steps reopen the capture
        f = seq[t]
        assert f.depth is None and f.color.shape == (H, W, 3)
        assert abs(float(f.color.mean()) - (20 + 30 * t)) < 4
        assert f.timestamp == pytest.approx(t / 24)
    sub = seq.subset("4:")
    assert len(sub) == 3 and abs(float(sub[0].color.mean()) - 140) < 4
    assert open_sequence(path, intrinsics="60,60,32,24").K[0, 0] == 60
    text = describe_sequence(seq)
    assert "input: video" in text and "frames: 7 at 24 fps" in text and "K: none" in text and "depth: none" in text


def test_corrupt_video_and_unknown_file(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 64)
    with pytest.raises(InputError, match=r"broken\.mp4"):
        open_sequence(tmp_path / "broken.mp4")
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(InputError, match=r"\.txt file; expected a video"):
        open_sequence(tmp_path / "notes.txt")


def test_image_folder_natural_order_and_single_image(tmp_path):
    folder = tmp_path / "imgs"
    for t in (0, 1, 2, 10):  # natural order: 2 before 10
        _write(folder / f"img{t}.jpg" if t == 10 else folder / f"img{t}.png", _color(t)[:, :, ::-1])
    (folder / "meta.json").write_text('{"fps": 12}')
    seq = open_sequence(folder)
    assert (seq.kind, len(seq), seq.fps, seq.K) == ("images", 4, 12.0, None)
    np.testing.assert_array_equal(seq[2].color, _color(2))
    assert seq[3].color.shape == (H, W, 3) and seq[3].depth is None
    one = open_sequence(folder / "img1.png", intrinsics="50,50,32,24")
    assert (one.kind, len(one)) == ("image", 1)
    np.testing.assert_array_equal(one[0].color, _color(1))
    # an RGB-D folder without depth/ is RGB-only input, cam_K.txt still used
    root = make_rgbd(tmp_path / "rgbonly", 2)
    for p in (root / "depth").iterdir():
        p.unlink()
    (root / "depth").rmdir()
    rgb_only = open_sequence(root)
    assert not rgb_only.has_depth and rgb_only.K is not None and rgb_only[1].depth is None


# --------------------------------------------------------------------------- arrays, real data, describe


def test_array_sequence_validates_and_cleans():
    colors = np.stack([_color(t) for t in range(3)])
    depths = np.ones((3, H, W), np.float64)
    depths[0, 0, 0] = np.nan
    masks = np.zeros((3, H, W), np.int64)
    masks[:, 5, 5] = 4
    seq = ArraySequence(colors, depths, K="40,40,32,24", fps=10, masks=masks)
    assert (seq.kind, len(seq), seq.has_depth, seq.has_masks) == ("arrays", 3, True, True)
    f = seq[2]
    assert f.depth.dtype == np.float32 and f.mask.dtype == np.int32 and f.timestamp == pytest.approx(0.2)
    assert seq[0].depth[0, 0] == 0.0 and not f.color.flags.writeable
    assert open_sequence(seq) is seq and len(open_sequence(seq, frames="1:")) == 2
    with pytest.raises(InputError, match=r"colors must be \(T, H, W, 3\) uint8"):
        ArraySequence(colors.astype(np.float32))
    with pytest.raises(InputError, match="depths must be"):
        ArraySequence(colors, depths[:, :5])
    with pytest.raises(InputError, match="masks must be"):
        ArraySequence(colors, masks=masks[:2])


@pytest.mark.parametrize("scene", [f"scene{i}" for i in range(6)])
def test_real_tabletop_frames(scene):
    seq = open_sequence(REAL / scene)
    assert (seq.kind, len(seq), seq.width, seq.height) == ("rgbd-dir", 1, 640, 480)
    np.testing.assert_allclose(seq.K[0], [612.937, 0.0, 322.549])
    f = seq[0]
    valid = f.depth[f.depth > 0]
    # a RealSense on a tabletop: most readings between 0.2 m and 10 m, some holes
    assert 0.02 < (f.depth == 0).mean() < 0.3 and 0.2 < np.median(valid) < 3.0 and valid.max() < 10.0
    assert f.color.std() > 20  # a real picture, not a blank frame


def test_describe_sequence(tmp_path):
    text = describe_sequence(open_sequence(make_rgbd(tmp_path / "seq", 25, masks=True)))
    assert "rgbd-dir" in text and "frames: 25 at 30 fps" in text and "64x48" in text
    assert "fx=500.000 fy=510.000" in text
    # valid depths run 0.80 .. 1.04 m over 25 frames; 16 of 3072 pixels have none
    assert "depth: 0.800 / " in text and "/ 1.040 m" in text and "0.5% invalid" in text
    assert "over 10 sampled frame(s)" in text and "masks: yes, 3 instance id(s) [1, 2, 3]" in text
    tum = describe_sequence(open_sequence(make_tum(tmp_path / "tum", 3), intrinsics="1,1,0,0"))
    assert "note: dropped 1 of 4" in tum
    real = describe_sequence(open_sequence(REAL / "scene0"))
    assert "depth: 0.661 / 0.876 / 8.992 m" in real and "7.9% invalid" in real
    rgb = describe_sequence(ArraySequence(np.zeros((2, 4, 4, 3), np.uint8)))
    assert "K: none" in rgb and "depth: none" in rgb and "masks: none" in rgb


def test_masks_false_ignores_the_inputs_masks(tmp_path):
    from ovow.synth import SynthConfig, generate

    seq_dir = generate(tmp_path / "seq", SynthConfig(seed=0, n_frames=2, size=64, n_objects=3))
    assert open_sequence(seq_dir).has_masks
    seq = open_sequence(seq_dir, masks=False)
    assert not seq.has_masks and seq[0].mask is None
