"""``prepare scared``: a tiny fake raw SCARED release -> AF-SfMLearner layout -> loaders read it back."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import av
import numpy as np
import pytest
import tifffile

from endodac_recipe.data import (
    DataWarning,
    build_depth_eval_dataset,
    build_pose_eval_dataset,
    build_train_dataset,
    read_split_file,
)
from endodac_recipe.prepare import main as prepare_main

W, H = 64, 48  # one view; the video stacks two: 64 x 96
TOP, BOTTOM = (200, 40, 40), (30, 60, 220)


def _write_stacked_mp4(path: Path, n: int) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = W, 2 * H, "yuv420p"
        stream.options = {"crf": "10"}
        for i in range(n):
            frame = np.zeros((2 * H, W, 3), np.uint8)
            frame[:H] = TOP
            frame[:H, : 4 * (i + 1)] = (250, 250, 250)  # a bar whose width encodes the frame number
            frame[H:] = BOTTOM
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _pose(k: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [0.3 * k, 0.1 * k * k, -0.2 * k]
    return pose


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tar.addfile(info, io.BytesIO(data))


def write_raw_keyframe(raw: Path, dataset: int, keyframe: int, n: int) -> Path:
    data = raw / f"dataset_{dataset}" / f"keyframe_{keyframe}" / "data"
    data.mkdir(parents=True)
    _write_stacked_mp4(data / "rgb.mp4", n)
    with tarfile.open(data / "scene_points.tar.gz", "w:gz") as tar:
        for k in range(n):
            points = np.zeros((2 * H, W, 3), np.float32)
            points[:H] = (1.0, 2.0, 30.0 + k)  # left view: Z = 30 + k mm
            points[H:] = (3.0, 4.0, 500.0)  # right view
            buf = io.BytesIO()
            tifffile.imwrite(buf, points, photometric="rgb")
            _add(tar, f"scene_points{k:06d}.tiff", buf.getvalue())
    with tarfile.open(data / "frame_data.tar.gz", "w:gz") as tar:
        for k in range(n):
            frame = {
                "camera-calibration": {"KL": [[1000, 0, 640], [0, 1000, 512], [0, 0, 1]], "DL": [[0, 0, 0, 0, 0]]},
                "camera-pose": _pose(k).tolist(),
                "timestamp": k,
            }
            _add(tar, f"frame_data{k:06d}.json", json.dumps(frame).encode())
    return data


def test_prepare_scared_converts_raw_release_and_loaders_read_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw, out = tmp_path / "raw", tmp_path / "out"
    write_raw_keyframe(raw, 8, 0, 5)  # datasets 8-9 number keyframes from 0: becomes keyframe1
    write_raw_keyframe(raw, 5, 4, 6)  # AF's test folder and pose sequence 1
    assert prepare_main(["scared", "--raw", str(raw), "--output", str(out)]) == 0
    assert "dataset8/keyframe1 (raw keyframe_0): 5 frames, 5 scene_points, 5 frame_data" in capsys.readouterr().err
    data = out / "dataset8/keyframe1/image_02/data"
    assert sorted(p.name for p in data.glob("*.png")) == [f"{i:010d}.png" for i in range(1, 6)]
    assert sorted(p.name for p in (data / "groundtruth").iterdir()) == [f"scene_points{k:06d}.tiff" for k in range(5)]
    assert sorted(p.name for p in (data / "frame_data").iterdir()) == [f"frame_data{k:06d}.json" for k in range(5)]
    assert not (out / "dataset8/keyframe0").exists()
    # Split files with AF's folder assignment; training reads the left (top) view, frames in order.
    train = read_split_file(out / "splits" / "train_files.txt")
    assert [(ln.folder, ln.frame_index) for ln in train] == [("dataset8/keyframe1", i) for i in (2, 3, 4)]
    ds = build_train_dataset("scared", out, height=H, width=W, augment=False)
    sample = ds[0]  # line "dataset8/keyframe1 2": frames 2, 1, 3
    for f, frame in enumerate((2, 1, 3)):
        row = sample.color[f, :, H // 2].numpy() * 255
        bar = int((row.mean(0) > 240).sum())
        assert abs(bar - 4 * frame) <= 1, (frame, bar)
        np.testing.assert_allclose(row[:, -5], TOP, atol=12)  # top half of the stacked video
    # Depth evaluation: left rows of scene_points{index-1}, Z channel; gt_depths.npz in split order.
    depth_ds = build_depth_eval_dataset("scared", out, height=24, width=32)
    test_lines = read_split_file(out / "splits" / "test_files.txt")
    assert {ln.folder for ln in test_lines} == {"dataset5/keyframe4"}
    gt = np.load(out / "splits" / "gt_depths.npz")["data"]
    assert gt.shape == (len(test_lines), H, W)
    for i, line in enumerate(test_lines):
        depth = depth_ds[i].depth_gt
        assert depth.shape == (H, W) and _all_equal(depth.numpy(), 30.0 + line.frame_index - 1)
        assert np.all(gt[i] == 30.0 + line.frame_index - 1)
    poses = np.load(out / "splits" / "gt_poses_sequence1.npz")["data"]
    assert poses.shape == (5, 4, 4)
    np.testing.assert_allclose(poses[2], _pose(3) @ np.linalg.inv(_pose(2)), atol=1e-6)
    pairs = build_pose_eval_dataset("scared", out, height=24, width=32)
    np.testing.assert_allclose(pairs[2].pose_gt.numpy(), poses[2])


def _all_equal(array: np.ndarray, value: float) -> bool:
    return bool(np.all(array == np.float32(value)))


def test_prepare_scared_copies_given_splits_and_warns_on_missing(tmp_path: Path) -> None:
    raw, out, splits = tmp_path / "raw", tmp_path / "out", tmp_path / "splits"
    write_raw_keyframe(raw, 1, 1, 4)
    splits.mkdir()
    (splits / "train_files.txt").write_text("dataset1/keyframe1\t2\tl\ndataset1/keyframe1\t3\tl\n")
    (splits / "test_files.txt").write_text("dataset7/keyframe4\t10\tl\n")  # a keyframe not converted
    with pytest.warns(DataWarning, match="not exporting"):
        assert prepare_main(["scared", "--raw", str(raw), "--output", str(out), "--splits", str(splits)]) == 0
    assert (out / "splits" / "train_files.txt").read_text() == (splits / "train_files.txt").read_text()
    assert not (out / "splits" / "gt_depths.npz").exists()
    assert len(build_train_dataset("scared", out, height=24, width=32)) == 2


def test_prepare_scared_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "raw").mkdir()
    assert prepare_main(["scared", "--raw", str(tmp_path / "raw"), "--output", str(tmp_path / "out")]) == 2
    assert "no rgb.mp4" in capsys.readouterr().err
    data = tmp_path / "raw2" / "dataset_2" / "keyframe_1" / "data"
    data.mkdir(parents=True)
    (data / "rgb.mp4").write_bytes(b"not a video at all")
    assert prepare_main(["scared", "--raw", str(tmp_path / "raw2"), "--output", str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err
    assert "rgb.mp4" in err and "cannot decode" in err


def test_a_data_set_that_does_not_fit_ends_with_one_line_and_is_not_marked_complete(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from endodac_recipe.data.synthetic.dataset import MARKER
    from recipe_fixtures import file_size_limit

    out = tmp_path / "synthetic"
    args = ["synthetic", "--output", str(out), "--frames", "30", "--width", "64", "--height", "48"]
    with file_size_limit(2048):  # a 64x48 noisy frame is a larger PNG
        code = prepare_main(args)
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    line = [line for line in err.splitlines() if line.strip()][-1]
    assert line.startswith("error: ") and "File too large" in line and "Free disk space" in line, line
    assert not (out / MARKER).exists()  # what was written is not taken for a finished data set
