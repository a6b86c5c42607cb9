"""Hamlyn (rectified release) and C3VD evaluation loaders: crops, units, caps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image

from endodac_recipe.data import DataError, build_depth_eval_dataset


def _columns(width: int, height: int, offset: int = 1) -> np.ndarray:
    """uint16 depth whose value is column index + offset (mm), to see exactly which columns survive."""
    return np.tile(np.arange(width, dtype=np.uint16) + offset, (height, 1))


def _write_hamlyn_sequence(root: Path, name: str, width: int, height: int, stems: list[str]) -> None:
    for sub in ("image01", "depth01"):
        (root / name / sub).mkdir(parents=True)
    for stem in stems:
        img = np.zeros((height, width, 3), np.uint8)
        img[:, 180:590] = (180, 60, 50)  # what survives the >13 crop is reddish; the rest is black
        Image.fromarray(img).save(root / name / "image01" / f"{stem}.jpg", quality=95)
        Image.fromarray(_columns(width, height)).save(root / name / "depth01" / f"{stem}.png")


def test_hamlyn_crop_for_sequences_above_13_and_units(tmp_path: Path) -> None:
    _write_hamlyn_sequence(tmp_path, "rectified01", 64, 48, ["0000000000", "0000000001"])
    _write_hamlyn_sequence(tmp_path, "rectified14", 720, 288, ["0000000005"])
    ds = build_depth_eval_dataset("hamlyn", tmp_path, height=32, width=40)
    assert len(ds) == 3 and ds.depth_cap_mm == (1e-3, 150.0) and ds.normalized_K is None
    small = ds[0]
    assert small.name == "rectified01 0000000000"
    assert small.image.shape == (3, 32, 40) and small.image.dtype == torch.float32
    assert small.depth_gt.shape == (48, 64) and small.depth_gt.dtype == torch.float32
    np.testing.assert_array_equal(small.depth_gt.numpy(), _columns(64, 48).astype(np.float32))  # mm, no crop
    wide = ds[2]
    assert wide.name == "rectified14 0000000005"
    # PIL box (180, 0, 590, 288): columns 180..589 of image and ground truth.
    assert wide.depth_gt.shape == (288, 410)
    assert float(wide.depth_gt[0, 0]) == 181.0 and float(wide.depth_gt[0, -1]) == 590.0
    assert float(wide.image[0].min()) > 0.5  # only the reddish part is left after the crop
    assert wide.image.shape == (3, 32, 40)


def test_hamlyn_missing_ground_truth_and_empty_root(tmp_path: Path) -> None:
    _write_hamlyn_sequence(tmp_path, "rectified02", 64, 48, ["0000000000"])
    (tmp_path / "rectified02" / "depth01" / "0000000000.png").unlink()
    with pytest.raises(DataError, match=r"0000000000.jpg: its ground truth .*0000000000.png does not exist"):
        build_depth_eval_dataset("hamlyn", tmp_path, height=32, width=40)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no Hamlyn frames"):
        build_depth_eval_dataset("hamlyn", tmp_path / "empty", height=32, width=40)


def _write_c3vd_frame(folder: Path, stem: str, depth: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    img = np.zeros((1080, 1350, 3), np.uint8)
    img[180:900, 200:1150] = (200, 120, 100)
    Image.fromarray(img).save(folder / f"{stem}_color.png", compress_level=1)
    tifffile.imwrite(folder / f"{stem}_depth.tiff", depth)


def test_c3vd_crop_and_16_bit_scaling(tmp_path: Path) -> None:
    raw = (_columns(1350, 1080, offset=0) * 40).astype(np.uint16)  # column c holds 40 c
    raw[500, 600] = 65535
    _write_c3vd_frame(tmp_path / "cecum_t1_a", "0", raw)
    ds = build_depth_eval_dataset("c3vd", tmp_path, height=64, width=80)
    assert len(ds) == 1 and ds.depth_cap_mm == (1e-3, 100.0) and ds.normalized_K is None
    s = ds[0]
    assert s.name == "cecum_t1_a 0" and s.image.shape == (3, 64, 80)
    # Rows 180..899 and columns 200..1149; 0..65535 maps to 0..100 mm.
    assert s.depth_gt.shape == (720, 950) and s.depth_gt.dtype == torch.float32
    np.testing.assert_allclose(float(s.depth_gt[0, 0]), 40 * 200 * 100 / 65535, rtol=1e-6)
    np.testing.assert_allclose(float(s.depth_gt[500 - 180, 600 - 200]), 100.0, rtol=1e-6)
    assert float(s.image.min()) > 0.3  # the black border was cropped away


def test_c3vd_rejects_float_depth_and_missing_depth(tmp_path: Path) -> None:
    _write_c3vd_frame(tmp_path / "v", "3", np.zeros((1080, 1350), np.float32))
    ds = build_depth_eval_dataset("c3vd", tmp_path, height=64, width=80)
    with pytest.raises(DataError, match="16-bit"):
        ds[0]
    (tmp_path / "v" / "3_depth.tiff").unlink()
    with pytest.raises(DataError, match="3_depth.tiff does not exist"):
        build_depth_eval_dataset("c3vd", tmp_path, height=64, width=80)
