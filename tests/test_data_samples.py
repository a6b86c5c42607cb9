"""Typed samples and batches, K per scale, augmentation (shared jitter, flip), DataLoader workers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from endodac_recipe.data import (
    SCARED_NORMALIZED_K,
    AugmentConfig,
    ColorJitterDraw,
    TrainBatch,
    apply_color_jitter,
    as_normalized_K,
    build_train_dataset,
    collate_train,
    intrinsics_pyramid,
)


def test_intrinsics_pyramid_scales_rows_by_integer_sizes() -> None:
    k_norm = np.array([[0.7, 0.0, 0.45, 0.0], [0.0, 0.9, 0.55, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    K, inv_K = intrinsics_pyramid(k_norm, height=100, width=150, num_scales=4)
    assert K.shape == (4, 4, 4) and K.dtype == torch.float32 and inv_K.shape == (4, 4, 4)
    for s in range(4):
        w, h = 150 // 2**s, 100 // 2**s  # 150, 75, 37, 18 and 100, 50, 25, 12: floor, as the reference
        expected = np.array([[0.7 * w, 0, 0.45 * w, 0], [0, 0.9 * h, 0.55 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        np.testing.assert_allclose(K[s].numpy(), expected, rtol=1e-6)
        np.testing.assert_allclose((K[s] @ inv_K[s]).numpy(), np.eye(4), atol=1e-5)
    # The reference's numbers at 320x256 (ShuweiShao/AF-SfMLearner `datasets/scared_dataset.py`, `mono_dataset.py`).
    K0 = intrinsics_pyramid(SCARED_NORMALIZED_K, 256, 320, 1)[0][0]
    np.testing.assert_allclose([K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]], [262.4, 261.12, 160.0, 128.0], rtol=1e-6)


def test_as_normalized_K_accepts_3x3_and_rejects_pixel_units() -> None:
    out = as_normalized_K([[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    assert out.shape == (4, 4) and out.dtype == np.float32 and out[3, 3] == 1.0
    with pytest.raises(ValueError, match="pixel units"):
        as_normalized_K([[262.4, 0, 160], [0, 261.1, 128], [0, 0, 1]])
    with pytest.raises(ValueError, match="shape"):
        as_normalized_K(np.eye(2))


def _write_frames(folder: Path, n: int, size: tuple[int, int] = (40, 30), same: bool = False) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    arrays = []
    for i in range(n):
        arr = base if same else np.roll(base, i, axis=1)
        Image.fromarray(arr).save(folder / f"frame_{i:04d}.png")
        arrays.append(arr)
    return arrays


def test_color_jitter_matches_torchvision_pil_functions() -> None:
    tf = pytest.importorskip("torchvision.transforms.functional")
    img = Image.fromarray(np.random.default_rng(1).integers(0, 256, (20, 24, 3), dtype=np.uint8))
    draw = ColorJitterDraw(brightness=1.13, contrast=0.87, saturation=1.19, hue=-0.07, order=(3, 0, 2, 1))
    expected = img
    for op in draw.order:
        expected = [
            lambda x: tf.adjust_brightness(x, draw.brightness),
            lambda x: tf.adjust_contrast(x, draw.contrast),
            lambda x: tf.adjust_saturation(x, draw.saturation),
            lambda x: tf.adjust_hue(x, draw.hue),
        ][op](expected)
    ours = np.asarray(apply_color_jitter(img, draw), dtype=int)
    assert np.abs(ours - np.asarray(expected, dtype=int)).max() <= 1


def test_jitter_is_one_draw_shared_by_all_frames(tmp_path: Path) -> None:
    _write_frames(tmp_path / "seq", 6, same=True)  # identical frames: a shared draw keeps them identical
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=20, seed=3)
    jittered = 0
    for i in range(len(ds)):
        s = ds[i]
        if not torch.equal(s.color, s.color_aug):
            jittered += 1
            for f in range(1, 3):
                assert torch.equal(s.color_aug[f], s.color_aug[0]), "frames got different jitter"
        for f in range(1, 3):
            assert torch.equal(s.color[f], s.color[0])  # same flip for all frames too
    assert jittered > 0


def test_flip_mirrors_every_frame_and_reflects_cx(tmp_path: Path) -> None:
    _write_frames(tmp_path / "seq", 5)
    k = [[0.8, 0, 0.3], [0, 1.0, 0.5], [0, 0, 1]]
    always = AugmentConfig(flip_prob=1.0, jitter_prob=0.0)
    plain = build_train_dataset("folder", tmp_path / "seq", height=30, width=40, intrinsics=k, augment=False)
    flipped = build_train_dataset("folder", tmp_path / "seq", height=30, width=40, intrinsics=k)
    flipped.augment_config = always
    a, b = plain[1], flipped[1]
    assert torch.equal(b.color, torch.flip(a.color, dims=[-1]))  # same size: LANCZOS is the identity
    assert torch.equal(b.color_aug, b.color)
    assert float(a.K[0, 0, 2]) == pytest.approx(0.3 * 40) and float(b.K[0, 0, 2]) == pytest.approx(0.7 * 40)


def test_augmentation_is_reproducible_per_seed_epoch_and_index(tmp_path: Path) -> None:
    _write_frames(tmp_path / "seq", 12)
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=20, seed=7)
    first = [ds[i].color_aug for i in range(len(ds))]
    again = [ds[i].color_aug for i in range(len(ds))]
    assert all(torch.equal(x, y) for x, y in zip(first, again))
    ds.set_epoch(1)
    other = [ds[i].color_aug for i in range(len(ds))]
    assert not all(torch.equal(x, y) for x, y in zip(first, other))


def test_collate_and_batch_methods(tmp_path: Path) -> None:
    _write_frames(tmp_path / "seq", 6)
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=24, augment=False)
    batch = collate_train([ds[0], ds[1], ds[2]])
    assert isinstance(batch, TrainBatch) and len(batch) == 3
    assert batch.color.shape == (3, 3, 3, 16, 24) and batch.color.dtype == torch.float32
    assert batch.K.shape == (3, 4, 4, 4) and batch.index.tolist() == [0, 1, 2] and batch.index.dtype == torch.long
    assert batch.names == ["seq 2", "seq 3", "seq 4"] and batch.intrinsics_known is False
    assert torch.equal(batch.frame(-1), batch.color[:, 1])
    moved = batch.to("cpu")
    assert torch.equal(moved.color_aug, batch.color_aug) and moved.frame_ids == (0, -1, 1)
    with pytest.raises(KeyError):
        batch.frame(2)
    other = build_train_dataset("folder", tmp_path / "seq", height=16, width=24, frame_ids=(0, 1), augment=False)
    with pytest.raises(ValueError, match="frame_ids"):
        collate_train([ds[0], other[0]])


def test_dataloader_with_two_workers(tmp_path: Path) -> None:
    _write_frames(tmp_path / "seq", 10)
    ds = build_train_dataset("folder", tmp_path / "seq", height=16, width=20, seed=0)
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_train, drop_last=True)
    batches = list(loader)
    assert len(batches) == 2 and all(b.color.shape == (4, 3, 3, 16, 20) for b in batches)
    # With a seed, the draw depends only on (seed, epoch, index): workers give the in-process result.
    assert torch.equal(batches[1].color_aug[0], ds[4].color_aug)
