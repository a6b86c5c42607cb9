"""SCARED in the AF-SfMLearner layout: indexing, channels, poses, exports and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image
from torch.utils.data import DataLoader

from endodac_recipe.data import (
    SCARED_NORMALIZED_K,
    DataError,
    DataWarning,
    build_depth_eval_dataset,
    build_pose_eval_dataset,
    build_train_dataset,
    collate_depth_eval,
    collate_pose_pairs,
    export_gt_depths,
    export_gt_poses,
)

W, H = 32, 24


def _colour(i: int) -> tuple[int, int, int]:
    """Frame i (1-based) is a flat colour that encodes i."""
    return (10 * i, 200 - 10 * i, 77)


def _pose(k: int) -> np.ndarray:
    a = math.radians(2.0 * k)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    pose[:3, 3] = [0.5 * k, -0.2 * k, 0.1 * k * k]
    return pose


def write_scared_keyframe(root: Path, folder: str, n: int, *, stacked: bool = False) -> Path:
    """Frames 1..n (PNG), scene_points 0..n-1 (Z = 20 + k mm, X = -5, Y = 7) and frame_data 0..n-1."""
    data = root / folder / "image_02" / "data"
    (data / "groundtruth").mkdir(parents=True, exist_ok=True)
    (data / "frame_data").mkdir(parents=True, exist_ok=True)
    for i in range(1, n + 1):
        Image.new("RGB", (W, H), _colour(i)).save(data / f"{i:010d}.png")
    for k in range(n):
        points = np.zeros((2 * H if stacked else H, W, 3), np.float32)
        points[:H] = (-5.0, 7.0, 20.0 + k)
        points[0, 0, 2] = np.nan  # unknown pixel
        if stacked:
            points[H:] = (1.0, 2.0, 999.0)  # the right view, below the left one
        tifffile.imwrite(data / "groundtruth" / f"scene_points{k:06d}.tiff", points, photometric="rgb")
        frame = {
            "camera-calibration": {"KL": [[100, 0, 16], [0, 100, 12], [0, 0, 1]]},
            "camera-pose": _pose(k).tolist(),
        }
        (data / "frame_data" / f"frame_data{k:06d}.json").write_text(json.dumps(frame))
    return data


def write_split(root: Path, name: str, lines: list[str]) -> Path:
    path = root / "splits" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))  # no trailing newline, as some reference files
    return path


@pytest.fixture()
def scared_root(tmp_path: Path) -> Path:
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", 8)
    write_scared_keyframe(tmp_path, "dataset2/keyframe4", 6, stacked=True)
    write_split(
        tmp_path, "train_files.txt", ["dataset1/keyframe1\t5\tl", "dataset1/keyframe1 2 l", "dataset1/keyframe1\t7\tl"]
    )
    write_split(
        tmp_path, "test_files.txt", ["dataset2/keyframe4\t4\tl", "dataset1/keyframe1\t3\tl", "dataset2/keyframe4\t2\tl"]
    )
    write_split(tmp_path, "test_files_sequence1.txt", [f"dataset2/keyframe4\t{i}\tl" for i in range(1, 6)])
    return tmp_path


def test_train_samples_shapes_units_and_neighbour_indexing(scared_root: Path) -> None:
    ds = build_train_dataset("scared", scared_root, height=12, width=16, augment=False)
    assert len(ds) == 3 and ds.depth_cap_mm == (1e-3, 150.0) and ds.intrinsics_known
    np.testing.assert_array_equal(ds.normalized_K, SCARED_NORMALIZED_K)
    s = ds[0]
    assert s.name == "dataset1/keyframe1 5" and s.frame_ids == (0, -1, 1) and s.index == 0
    assert s.color.shape == (3, 3, 12, 16) and s.color.dtype == torch.float32
    assert 0.0 <= float(s.color.min()) and float(s.color.max()) <= 1.0
    # Line "dataset1/keyframe1 5": frames 5, 4, 6 of the 1-based %010d.png files, in frame_ids order.
    for f, frame in zip(range(3), (5, 4, 6)):
        np.testing.assert_allclose(s.color[f, :, 3, 3].numpy(), np.array(_colour(frame)) / 255, atol=1e-6)
    assert s.K.shape == (4, 4, 4) and s.inv_K.shape == (4, 4, 4)
    np.testing.assert_allclose(s.K[0, :2, :3].numpy(), [[0.82 * 16, 0, 8], [0, 1.02 * 12, 6]], rtol=1e-6)
    np.testing.assert_allclose(s.K[1, :2, :3].numpy(), [[0.82 * 8, 0, 4], [0, 1.02 * 6, 3]], rtol=1e-6)


def test_synthetic_kind_takes_K_from_frame_data(scared_root: Path) -> None:
    ds = build_train_dataset("synthetic", scared_root, height=12, width=16, augment=False)
    np.testing.assert_allclose(ds.normalized_K[:2, :3], [[100 / W, 0, 16 / W], [0, 100 / H, 12 / H]], rtol=1e-6)
    np.testing.assert_allclose(ds[0].K[0, 0, 0].item(), 100 / W * 16, rtol=1e-6)


def test_depth_eval_reads_z_of_the_zero_based_tiff_left_view(scared_root: Path) -> None:
    ds = build_depth_eval_dataset("scared", scared_root, height=12, width=16)
    assert len(ds) == 3 and ds.depth_cap_mm == (1e-3, 150.0)
    names = [ds[i].name for i in range(3)]
    assert names == ["dataset2/keyframe4 4", "dataset1/keyframe1 3", "dataset2/keyframe4 2"]  # split order
    for i, frame in enumerate((4, 3, 2)):
        sample = ds[i]
        assert sample.image.shape == (3, 12, 16) and sample.image.dtype == torch.float32
        np.testing.assert_allclose(sample.image[:, 5, 5].numpy(), np.array(_colour(frame)) / 255, atol=1e-6)
        # Native size, left view only (the stacked TIFF's lower half is dropped), Z channel in mm,
        # from scene_points{frame - 1}; NaN becomes 0 (unknown).
        assert sample.depth_gt.shape == (H, W) and sample.depth_gt.dtype == torch.float32
        assert float(sample.depth_gt[0, 0]) == 0.0
        assert torch.all(sample.depth_gt.flatten()[1:] == 20.0 + frame - 1)


def test_pose_pairs_and_exports(scared_root: Path) -> None:
    ds = build_pose_eval_dataset("scared", scared_root, height=12, width=16)
    assert len(ds) == 5
    pair = ds[2]  # line k = 3: target frame 3, source frame 4, T = P_3 P_2^-1 (JSONs 0-based)
    assert pair.name == "dataset2/keyframe4 3"
    np.testing.assert_allclose(pair.target[:, 0, 0].numpy(), np.array(_colour(3)) / 255, atol=1e-6)
    np.testing.assert_allclose(pair.source[:, 0, 0].numpy(), np.array(_colour(4)) / 255, atol=1e-6)
    np.testing.assert_allclose(pair.pose_gt.numpy(), _pose(3) @ np.linalg.inv(_pose(2)), atol=1e-6)
    poses = np.load(export_gt_poses(scared_root))["data"]
    assert poses.shape == (5, 4, 4) and poses.dtype == np.float32
    np.testing.assert_allclose(poses[4], _pose(5) @ np.linalg.inv(_pose(4)), atol=1e-5)
    path = export_gt_depths(scared_root)
    assert path == scared_root / "splits" / "gt_depths.npz"
    depths = np.load(path)["data"]
    assert depths.shape == (3, H, W) and depths.dtype == np.float32
    assert [float(d[5, 5]) for d in depths] == [23.0, 22.0, 21.0]  # test_files order, frame - 1


def test_evaluation_batches(scared_root: Path) -> None:
    depth_ds = build_depth_eval_dataset("scared", scared_root, height=12, width=16)
    batch = next(iter(DataLoader(depth_ds, batch_size=2, collate_fn=collate_depth_eval)))
    assert batch.image.shape == (2, 3, 12, 16) and len(batch) == 2
    assert [d.shape for d in batch.depth_gt] == [(H, W), (H, W)] and batch.names == [
        "dataset2/keyframe4 4",
        "dataset1/keyframe1 3",
    ]
    pose_ds = build_pose_eval_dataset("scared", scared_root, height=12, width=16)
    pairs = next(iter(DataLoader(pose_ds, batch_size=3, collate_fn=collate_pose_pairs)))
    assert pairs.target.shape == pairs.source.shape == (3, 3, 12, 16) and pairs.pose_gt.shape == (3, 4, 4)
    np.testing.assert_allclose(pairs.pose_gt[1].numpy(), pose_ds.poses_gt[1])


def test_missing_neighbour_frame_names_file_and_line(scared_root: Path) -> None:
    (scared_root / "dataset1/keyframe1/image_02/data/0000000008.png").unlink()
    with pytest.raises(DataError) as err:
        build_train_dataset("scared", scared_root, height=12, width=16)
    message = str(err.value)
    assert "train_files.txt line 3" in message and "0000000008.png" in message and "does not exist" in message
    assert "frames 1..7" in message


def test_split_line_naming_a_missing_frame_and_skip_bad(scared_root: Path) -> None:
    split = write_split(
        scared_root, "train_files.txt", ["dataset1/keyframe1 5 l", "dataset1/keyframe1 40 l", "dataset9/keyframe1 3 l"]
    )
    with pytest.raises(DataError) as err:
        build_train_dataset("scared", scared_root, height=12, width=16)
    message = str(err.value)
    assert f"{split} line 2" in message and "0000000040.png" in message
    assert f"{split} line 3" in message and "dataset9/keyframe1" in message and "2 of 3 samples" in message
    with pytest.warns(DataWarning, match="skipped 2 of 3 samples"):
        ds = build_train_dataset("scared", scared_root, height=12, width=16, skip_bad=True)
    assert len(ds) == 1 and ds[0].name == "dataset1/keyframe1 5"


def test_malformed_split_line(scared_root: Path) -> None:
    write_split(scared_root, "train_files.txt", ["dataset1/keyframe1 5 l", "dataset1/keyframe1 five l"])
    with pytest.raises(DataError, match=r"train_files.txt line 2: frame index 'five' is not an integer"):
        build_train_dataset("scared", scared_root, height=12, width=16)


def test_truncated_image_is_named_and_skippable(scared_root: Path) -> None:
    bad = scared_root / "dataset1/keyframe1/image_02/data/0000000006.png"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    ds = build_train_dataset("scared", scared_root, height=12, width=16)
    with pytest.raises(DataError) as err:
        ds[0]  # line 1 needs frames 5, 4, 6
    assert "train_files.txt line 1" in str(err.value) and "0000000006.png" in str(err.value)
    with pytest.warns(DataWarning, match="skipped 2 of 3 samples"):  # lines 1 (5, 4, 6) and 3 (7, 6, 8)
        ds = build_train_dataset("scared", scared_root, height=12, width=16, skip_bad=True)
    assert [ds[i].name for i in range(len(ds))] == ["dataset1/keyframe1 2"]


def test_mixed_image_sizes_are_named(scared_root: Path) -> None:
    odd = scared_root / "dataset1/keyframe1/image_02/data/0000000004.png"
    Image.new("RGB", (W + 4, H), (1, 2, 3)).save(odd)
    ds = build_train_dataset("scared", scared_root, height=12, width=16)
    with pytest.raises(DataError) as err:
        ds[0]
    message = str(err.value)
    assert "0000000004.png" in message and "36x24" in message and "mixed image sizes" in message
    assert "train_files.txt line 1" in message


def test_missing_ground_truth_for_evaluation(scared_root: Path) -> None:
    (scared_root / "dataset1/keyframe1/image_02/data/groundtruth/scene_points000002.tiff").unlink()
    with pytest.raises(DataError, match=r"test_files.txt line 2.*scene_points000002.tiff"):
        build_depth_eval_dataset("scared", scared_root, height=12, width=16)


def test_missing_root_and_split_files_say_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="prepare synthetic"):
        build_train_dataset("synthetic", tmp_path / "nothing", height=12, width=16)
    tmp_path.joinpath("empty").mkdir()
    with pytest.raises(DataError, match="train_files.txt not found"):
        build_train_dataset("scared", tmp_path / "empty", height=12, width=16)
    with pytest.raises(ValueError, match="unknown training data kind"):
        build_train_dataset("kitti", tmp_path, height=12, width=16)
