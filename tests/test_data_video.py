"""Any camera: video files and frame folders, stride, crop, given or unknown intrinsics, bad input."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
import torch
from PIL import Image

from endodac_recipe.data import SCARED_NORMALIZED_K, DataError, DataWarning, build_train_dataset

W, H = 48, 32


def _frame(i: int) -> np.ndarray:
    """Frame i (0-based): a grey level encoding i, and a white left-column marker for crops and flips."""
    arr = np.full((H, W, 3), 20 + 15 * i, np.uint8)
    arr[:, :4] = 255
    return arr


def _write_folder(folder: Path, n: int, ext: str = "png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(_frame(i)).save(folder / f"{i + 1}.{ext}")  # natural order: 2 before 10


def _write_video(path: Path, n: int) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=25)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": "5"}
        for i in range(n):
            for packet in stream.encode(av.VideoFrame.from_ndarray(_frame(i), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _grey(sample_color: torch.Tensor) -> list[float]:
    return [float(sample_color[f, :, :, -8:].mean() * 255) for f in range(sample_color.shape[0])]


def test_folder_samples_unknown_intrinsics_and_natural_order(tmp_path: Path) -> None:
    _write_folder(tmp_path / "seq", 12)
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=24, augment=False)
    assert len(ds) == 10 and ds.normalized_K is None
    s = ds[8]  # target = 10th frame ("10.png"), neighbours 9.png and 11.png
    assert s.name == "seq 10" and s.intrinsics_known is False
    np.testing.assert_allclose(_grey(s.color), [20 + 15 * 9, 20 + 15 * 8, 20 + 15 * 10], atol=1.0)
    np.testing.assert_allclose(s.K[0, :2, :3].numpy(), SCARED_NORMALIZED_K[:2, :3] * [[24], [16]], rtol=1e-6)


def test_folder_of_sequences_stride_and_given_intrinsics(tmp_path: Path) -> None:
    _write_folder(tmp_path / "videos" / "a", 7)
    _write_folder(tmp_path / "videos" / "b", 5, ext="jpg")
    k = [[0.9, 0.0, 0.45], [0.0, 1.1, 0.52], [0.0, 0.0, 1.0]]
    ds = build_train_dataset("folder", tmp_path / "videos", height=16, width=24, stride=2, intrinsics=k, augment=False)
    names = [ds[i].name for i in range(len(ds))]
    assert names == ["a 3", "a 4", "a 5", "b 3"]  # neighbours i - 2 and i + 2 must exist in each sequence
    s = ds[0]
    np.testing.assert_allclose(_grey(s.color), [20 + 15 * 2, 20, 20 + 15 * 4], atol=1.0)
    assert s.intrinsics_known is True
    np.testing.assert_allclose(ds.normalized_K[:3, :3], k, rtol=1e-6)
    np.testing.assert_allclose(s.K[2, :2, :3].numpy(), np.array(k)[:2] * [[6], [4]], rtol=1e-6)


def test_crop_cuts_the_frame_and_renormalises_K(tmp_path: Path) -> None:
    _write_folder(tmp_path / "seq", 4)
    k = [[0.8, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]]
    crop = (4, 2, 44, 30)  # drops the white marker columns 0..3
    ds = build_train_dataset("folder", tmp_path / "seq", height=28, width=40, crop=crop, intrinsics=k, augment=False)
    s = ds[0]
    assert float(s.color[0].max()) * 255 < 60  # no marker left
    # Same pinhole: fx_px = 0.8 * 48 stays, cx_px = 0.5 * 48 - 4 (crop size 40 x 28 = output size).
    np.testing.assert_allclose(s.K[0, 0, 0].item(), 0.8 * 48, rtol=1e-6)
    np.testing.assert_allclose(s.K[0, 0, 2].item(), 0.5 * 48 - 4, rtol=1e-6)
    np.testing.assert_allclose(s.K[0, 1, 2].item(), 0.5 * 32 - 2, rtol=1e-6)
    with pytest.raises(ValueError, match="does not fit"):
        build_train_dataset("folder", tmp_path / "seq", height=16, width=24, crop=(0, 0, 60, 20))


def test_video_file_is_decoded_in_order(tmp_path: Path) -> None:
    _write_video(tmp_path / "clip.mp4", 6)
    ds = build_train_dataset(
        "video", tmp_path / "clip.mp4", height=16, width=24, augment=False, cache_dir=tmp_path / "cache"
    )
    assert len(ds) == 4 and ds[0].name == "clip 2" and ds[0].intrinsics_known is False
    for i in range(4):
        np.testing.assert_allclose(_grey(ds[i].color), [20 + 15 * (i + 1), 20 + 15 * i, 20 + 15 * (i + 2)], atol=4.0)
    # The decoded frames are cached and reused.
    cached = sorted((tmp_path / "cache").glob("clip-*/*.png"))
    assert len(cached) == 6
    stamp = cached[0].stat().st_mtime_ns
    build_train_dataset("video", tmp_path / "clip.mp4", height=16, width=24, cache_dir=tmp_path / "cache")
    assert cached[0].stat().st_mtime_ns == stamp


def test_video_too_short_and_undecodable(tmp_path: Path) -> None:
    _write_video(tmp_path / "short.mp4", 2)
    with pytest.raises(DataError) as err:
        build_train_dataset("video", tmp_path / "short.mp4", height=16, width=24, cache_dir=tmp_path / "cache")
    assert "short.mp4" in str(err.value) and "has 2 frame(s)" in str(err.value) and "at least 3" in str(err.value)
    (tmp_path / "broken.mp4").write_bytes(b"\x00\x01 not a video")
    with pytest.raises(DataError, match=r"broken.mp4: cannot decode the video"):
        build_train_dataset("video", tmp_path / "broken.mp4", height=16, width=24, cache_dir=tmp_path / "cache")


def test_mixed_sizes_and_truncated_frames_in_a_folder(tmp_path: Path) -> None:
    _write_folder(tmp_path / "seq", 8)
    Image.new("RGB", (W + 2, H)).save(tmp_path / "seq" / "5.png")
    with pytest.raises(DataError) as err:
        build_train_dataset("folder", tmp_path / "seq", height=16, width=24)
    message = str(err.value)
    assert "5.png is 50x32" in message and "1.png is 48x32" in message and "mixed image sizes" in message
    with pytest.warns(DataWarning, match="skipped 3 of 6 samples"):  # targets 4, 5, 6 use frame 5
        ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=24, skip_bad=True)
    assert [ds[i].name for i in range(len(ds))] == ["seq 2", "seq 3", "seq 7"]
    _write_folder(tmp_path / "seq", 8)
    data = (tmp_path / "seq" / "3.png").read_bytes()
    (tmp_path / "seq" / "3.png").write_bytes(data[:60])
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=24)  # the header is intact
    with pytest.raises(DataError, match=r"frame 2: .*3.png: cannot read the image"):
        ds[0]  # target 2 needs frames 2, 1, 3
    with pytest.warns(DataWarning, match="skipped 3 of 6 samples"):  # skip_bad verifies every frame first
        ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=24, skip_bad=True)
    assert [ds[i].name for i in range(len(ds))] == ["seq 5", "seq 6", "seq 7"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no image frames"):
        build_train_dataset("folder", empty, height=16, width=24)
