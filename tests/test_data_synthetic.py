"""The synthetic endoscopy generator: exact geometry, appearance, reproducibility, layout, command."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
import torch.nn.functional as F
from PIL import Image

from endodac_recipe.data import (
    SCENE_STYLES,
    DataError,
    LightConfig,
    SurfaceConfig,
    SyntheticConfig,
    SyntheticScene,
    TextureConfig,
    build_depth_eval_dataset,
    build_pose_eval_dataset,
    ensure_synthetic_dataset,
    generate_synthetic_dataset,
)
from endodac_recipe.prepare import main as prepare_main

FLAT = SurfaceConfig(amplitude_mm=0.0, distance_jitter=0.0)


def _rotation_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _rotation_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _pose(rot: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = origin
    return out


def _camera_rays(config: SyntheticConfig) -> np.ndarray:
    k = config.K
    v, u = np.mgrid[0 : config.height, 0 : config.width].astype(np.float64)
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)


def test_flat_surface_depth_matches_ray_plane_intersection() -> None:
    config = SyntheticConfig(width=48, height=40, scenes=("heightfield",), surface=FLAT, noise_std=0.0)
    scene = SyntheticScene(config, 3, 4)
    c2s = _pose(_rotation_x(12.0) @ _rotation_y(-7.0), (2.0, -3.0, 4.0))
    frame = scene.render(c2s)
    # Independent: ray o + s R r meets z = D at s = (D - o_z) / (R r)_z, and depth is s (r_z = 1).
    rays = _camera_rays(config)
    dirs = rays @ c2s[:3, :3].T
    expected = (scene.surface_distance_mm - c2s[2, 3]) / dirs[..., 2]
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (40, 48)
    np.testing.assert_allclose(frame.depth, expected, atol=2e-3)
    np.testing.assert_allclose(frame.points, rays * expected[..., None], atol=2e-3)
    assert frame.image.dtype == np.uint8 and frame.image.shape == (40, 48, 3)


def test_tube_depth_matches_cylinder_and_end_wall_intersection() -> None:
    surface = SurfaceConfig(amplitude_mm=0.0, distance_jitter=0.0, tube_bump=0.0, tube_radius_mm=20.0)
    config = SyntheticConfig(width=40, height=32, scenes=("tube",), surface=surface, noise_std=0.0)
    scene = SyntheticScene(config, 1, 4)
    c2s = _pose(_rotation_y(5.0), (1.5, -1.0, 0.0))
    frame = scene.render(c2s)
    dirs = _camera_rays(config) @ c2s[:3, :3].T
    o = c2s[:3, 3]
    a = dirs[..., 0] ** 2 + dirs[..., 1] ** 2
    b = 2 * (o[0] * dirs[..., 0] + o[1] * dirs[..., 1])
    c = o[0] ** 2 + o[1] ** 2 - 20.0**2
    t_wall = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    t_cap = (scene.surface_distance_mm - o[2]) / dirs[..., 2]
    expected = np.minimum(t_wall, t_cap)
    assert (t_wall < t_cap).mean() > 0.1 and (t_cap < t_wall).mean() > 0.1  # both surfaces are seen
    np.testing.assert_allclose(frame.depth, expected, atol=2e-3)


def _warp_error(
    target: torch.Tensor, source: torch.Tensor, depth: np.ndarray, pose: np.ndarray, k: np.ndarray
) -> float:
    """Mean |I_t - I_{t+1}(proj(K T D K^-1 p))| over pixels that project inside (independent warp)."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    points = np.stack([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth, np.ones_like(depth)])
    moved = np.tensordot(pose, points, axes=1)[:3]
    pu = k[0, 0] * moved[0] / moved[2] + k[0, 2]
    pv = k[1, 1] * moved[1] / moved[2] + k[1, 2]
    grid = torch.tensor(np.stack([pu / (width - 1) * 2 - 1, pv / (height - 1) * 2 - 1], -1)[None], dtype=torch.float32)
    warped = F.grid_sample(source[None], grid, align_corners=True)[0]
    inside = torch.tensor((pu >= 0) & (pu <= width - 1) & (pv >= 0) & (pv <= height - 1))
    return float((warped - target).abs().mean(0)[inside].mean())


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # Rendering tiny images with two OpenMP threads on a busy 2-core machine is ~30x slower than with
    # one (threads spin against other processes); restore the setting for other test modules.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


SMALL = SyntheticConfig(width=320, height=256, num_frames=24, num_sequences=3, test_sequences=1, noise_std=0.0, seed=5)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SyntheticConfig]:
    root = tmp_path_factory.mktemp("synthetic") / "data"
    generate_synthetic_dataset(root, SMALL, workers=0)
    return root, SMALL


def _warp_errors(root: Path, config: SyntheticConfig) -> dict[str, list[float]]:
    """Photometric error of warping frame k+1 into frame k with the ground truth and with wrong poses."""
    depth_ds = build_depth_eval_dataset("synthetic", root, height=config.height, width=config.width, split="sequence1")
    pose_ds = build_pose_eval_dataset("synthetic", root, height=config.height, width=config.width)
    out: dict[str, list[float]] = {"true": [], "identity": [], "inverse": [], "shift_1mm": []}
    for i in (1, 3, 5):
        pair = pose_ds[i]
        sample = depth_ds[i]
        assert sample.name == pair.name
        depth = sample.depth_gt.numpy().astype(np.float64)
        pose = pair.pose_gt.numpy().astype(np.float64)
        shifted = pose.copy()
        shifted[:3, 3] += [1.0, 0.0, 0.0]  # a 1 mm error, the size of one frame's motion
        for name, candidate in (
            ("true", pose),
            ("identity", np.eye(4)),
            ("inverse", np.linalg.inv(pose)),
            ("shift_1mm", shifted),
        ):
            out[name].append(_warp_error(pair.target, pair.source, depth, candidate, config.K))
    return out


def test_ground_truth_warp_beats_wrong_pose(small_dataset: tuple[Path, SyntheticConfig], tmp_path: Path) -> None:
    # Texture only (view-independent radiance): the exact geometry leaves only resampling error.
    albedo_only = replace(SMALL, light=LightConfig(ambient=1.0, diffuse=0.0, specular=0.0), vignetting=0.0)
    generate_synthetic_dataset(tmp_path / "albedo", albedo_only, workers=0)
    errors = _warp_errors(tmp_path / "albedo", albedo_only)
    assert max(errors["true"]) < 0.008, errors
    for wrong in ("identity", "inverse", "shift_1mm"):
        assert max(errors["true"]) < 0.2 * min(errors[wrong]), (wrong, errors)
    # Full lighting (light at the camera, inverse-square falloff, highlights): brightness changes
    # with the motion remain (what the appearance-flow module is for), still well below a wrong pose.
    errors = _warp_errors(*small_dataset)
    assert max(errors["true"]) < 0.02, errors
    for wrong in ("identity", "inverse", "shift_1mm"):
        assert max(errors["true"]) < 0.5 * min(errors[wrong]), (wrong, errors)


def test_inverse_square_falloff_and_specular_highlight() -> None:
    plain = TextureConfig(blotch_strength=0.0, fat_fraction=0.0, vessel_strength=0.0, grain_strength=0.0)
    light = LightConfig(ambient=0.0, specular=0.0, gamma=1.0, power=0.3, reference_distance_mm=50.0)
    config = SyntheticConfig(
        width=33,
        height=33,
        scenes=("heightfield",),
        surface=FLAT,
        texture=plain,
        light=light,
        noise_std=0.0,
        vignetting=0.0,
    )
    scene = SyntheticScene(config, 0, 2)
    distances = (40.0, 60.0)
    centre = []
    for d in distances:
        img = scene.render(_pose(np.eye(3), (0.0, 0.0, scene.surface_distance_mm - d))).image
        centre.append(img[16, 16].astype(np.float64))
    # Frontal plane, light at the camera: radiance = albedo * diffuse * (ref / d)^2 at the centre.
    expected_ratio = (distances[1] / distances[0]) ** 2
    np.testing.assert_allclose(centre[0] / centre[1], expected_ratio, rtol=0.03)
    expected_centre = np.array(plain.base_color) * light.diffuse * light.power * (50.0 / distances[0]) ** 2 * 255
    np.testing.assert_allclose(centre[0], expected_centre, atol=1.0)
    shiny = SyntheticScene(replace(config, light=replace(light, specular=0.5)), 0, 2)
    spec_img = shiny.render(_pose(np.eye(3), (0.0, 0.0, scene.surface_distance_mm - 40.0))).image.astype(float)
    gain = spec_img[16, 16].mean() - centre[0].mean()
    assert gain > 20  # a highlight where the surface faces the light
    assert abs(spec_img[0, 0].mean() - spec_img[16, 16].mean()) > 10  # and it is local


@pytest.mark.parametrize("style", SCENE_STYLES)
def test_scene_depth_range_and_motion_per_frame(style: str) -> None:
    config = SyntheticConfig(width=64, height=52)
    for seed in range(2):
        scene = SyntheticScene(config, (seed, 0), 120, style)
        depths = [scene.render(scene.camera_to_scene(i)).depth for i in (0, 60, 119)]
        assert 8.0 <= min(d.min() for d in depths)  # never inside the tissue
        assert np.median(np.concatenate([d.ravel() for d in depths])) <= 150.0  # mostly inside the caps
        steps, angles = [], []
        for i in range(119):
            rel = scene.world_to_camera(i + 1) @ np.linalg.inv(scene.world_to_camera(i))
            steps.append(np.linalg.norm(rel[:3, 3]))
            angles.append(math.degrees(math.acos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))))
        assert np.mean(steps) == pytest.approx(config.trajectory.speed_mm_per_frame, rel=0.02)
        # 'oblique' may damp the rotation to keep its rays off the grazing angle.
        target = config.trajectory.rotation_deg_per_frame
        assert 0.5 * target <= np.mean(angles) <= 1.1 * target
        if style != "oblique":
            assert np.mean(angles) == pytest.approx(target, rel=0.1)
        assert max(steps) < 3.0 and max(angles) < 1.0  # smooth: no jumps


def test_texture_is_reddish_with_detail() -> None:
    config = SyntheticConfig(width=96, height=80)
    scene = SyntheticScene(config, 0, 2)
    img = scene.render(scene.camera_to_scene(0), 0).image.astype(np.float64)
    mean = img.reshape(-1, 3).mean(0)
    assert mean[0] > mean[1] + 20 and mean[0] > mean[2] + 20
    assert img[..., 1].std() > 8  # vessels, blotches, grain and shading: not a flat colour


def _read_tree(root: Path) -> dict[str, bytes | np.ndarray]:
    out: dict[str, bytes | np.ndarray] = {}
    for path in sorted(root.rglob("*")):
        if path.is_file():
            rel = str(path.relative_to(root))
            out[rel] = np.asarray(Image.open(path)) if path.suffix == ".png" else path.read_bytes()
    return out


def test_generation_is_reproducible_from_seed(tmp_path: Path) -> None:
    config = SyntheticConfig(width=40, height=32, num_frames=9, num_sequences=3, test_sequences=1, seed=11)
    generate_synthetic_dataset(tmp_path / "a", config, workers=0)
    generate_synthetic_dataset(tmp_path / "b", config, workers=0)
    generate_synthetic_dataset(tmp_path / "c", replace(config, seed=12), workers=0)
    a, b, c = (_read_tree(tmp_path / n) for n in "abc")
    assert a.keys() == b.keys() == c.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(
        a["dataset1/keyframe1/image_02/data/0000000001.png"], c["dataset1/keyframe1/image_02/data/0000000001.png"]
    )


@pytest.mark.slow  # spawns worker processes (each imports torch): ~15 s on 2 cores
def test_workers_give_the_same_files_as_in_process(tmp_path: Path) -> None:
    config = SyntheticConfig(width=32, height=24, num_frames=60, num_sequences=3, test_sequences=1, seed=2)
    generate_synthetic_dataset(tmp_path / "a", config, workers=0)
    generate_synthetic_dataset(tmp_path / "b", config, workers=2)
    a, b = _read_tree(tmp_path / "a"), _read_tree(tmp_path / "b")
    assert a.keys() == b.keys()
    for key in a:
        if key.endswith(".png"):
            # Rendering threads may round a float differently at a pixel; allow one grey level.
            assert np.abs(a[key].astype(int) - b[key].astype(int)).max() <= 1, key
        elif key.endswith(".json") and "frame_data" in key:
            assert json.loads(a[key]) == json.loads(b[key]), key


def test_layout_file_formats_and_exports(small_dataset: tuple[Path, SyntheticConfig]) -> None:
    root, config = small_dataset
    lengths = config.sequence_lengths()
    data = root / "dataset3/keyframe1/image_02/data"  # a test sequence: all ground truth present
    pngs = sorted(p.name for p in data.glob("*.png"))
    assert pngs == [f"{i:010d}.png" for i in range(1, lengths[2] + 1)]  # 1-based, 10 digits
    assert sorted(p.name for p in (data / "groundtruth").iterdir()) == [
        f"scene_points{i:06d}.tiff"
        for i in range(lengths[2])  # 0-based, 6 digits
    ]
    assert sorted(p.name for p in (data / "frame_data").iterdir()) == [
        f"frame_data{i:06d}.json" for i in range(lengths[2])
    ]
    assert not (root / "dataset1/keyframe1/image_02/data/groundtruth").exists()  # scene_points="eval"
    # scene_points: X, Y, Z (mm) in that order for the pixel's ray; frame_data: pose and KL.
    points = tifffile.imread(data / "groundtruth" / "scene_points000004.tiff")
    assert points.shape == (256, 320, 3) and points.dtype == np.float32
    k = config.K
    v, u = np.mgrid[0:256, 0:320]
    np.testing.assert_allclose(points[..., 0], (u - k[0, 2]) / k[0, 0] * points[..., 2], atol=1e-3)
    np.testing.assert_allclose(points[..., 1], (v - k[1, 2]) / k[1, 1] * points[..., 2], atol=1e-3)
    assert 20 < points[..., 2].min() and points[..., 2].max() < 200
    frame0 = json.loads((data / "frame_data" / "frame_data000000.json").read_text())
    np.testing.assert_allclose(frame0["camera-pose"], np.eye(4), atol=1e-9)  # world = first camera
    np.testing.assert_allclose(frame0["camera-calibration"]["KL"], k)
    splits = root / "splits"
    expected_names = {"train_files.txt", "val_files.txt", "test_files.txt", "test_files_sequence1.txt"}
    assert expected_names <= {p.name for p in splits.iterdir()}
    for name in expected_names:
        for line in (splits / name).read_text().splitlines():
            folder, index, side = line.split()
            assert side == "l" and (root / folder / "image_02/data" / f"{int(index) + 1:010d}.png").is_file()
    test_lines = [ln.split() for ln in (splits / "test_files.txt").read_text().splitlines()]
    gt = np.load(splits / "gt_depths.npz")["data"]
    assert gt.shape == (len(test_lines), 256, 320) and gt.dtype == np.float32
    for row, (folder, index, _) in enumerate(test_lines):
        z = tifffile.imread(root / folder / "image_02/data/groundtruth" / f"scene_points{int(index) - 1:06d}.tiff")[
            ..., 2
        ]
        np.testing.assert_array_equal(gt[row], z)
    seq = [ln.split() for ln in (splits / "test_files_sequence1.txt").read_text().splitlines()]
    poses = np.load(splits / "gt_poses_sequence1.npz")["data"]
    assert poses.shape == (len(seq), 4, 4) == (lengths[2] - 1, 4, 4)
    for row, (folder, index, _) in enumerate(seq):
        fd = root / folder / "image_02/data/frame_data"
        p_a = np.array(json.loads((fd / f"frame_data{int(index) - 1:06d}.json").read_text())["camera-pose"])
        p_b = np.array(json.loads((fd / f"frame_data{int(index):06d}.json").read_text())["camera-pose"])
        np.testing.assert_allclose(poses[row], p_b @ np.linalg.inv(p_a), atol=1e-6)


def test_ensure_synthetic_dataset_is_idempotent(tmp_path: Path) -> None:
    config = SyntheticConfig(width=32, height=24, num_frames=9, num_sequences=3, test_sequences=1)
    root = ensure_synthetic_dataset(tmp_path / "syn", config)
    marker = root / "synthetic_config.json"
    stamp = marker.stat().st_mtime_ns
    assert ensure_synthetic_dataset(tmp_path / "syn", config) == root
    assert marker.stat().st_mtime_ns == stamp  # reused, not regenerated
    assert not list(tmp_path.glob(".syn.partial*"))
    with pytest.raises(DataError, match="another config"):
        ensure_synthetic_dataset(tmp_path / "syn", replace(config, seed=1))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not empty"):
        ensure_synthetic_dataset(tmp_path / "other", config)


def test_config_validation_errors() -> None:
    with pytest.raises(ValueError, match="at least 3 frames"):
        SyntheticConfig(num_frames=8, num_sequences=3, test_sequences=1)
    with pytest.raises(ValueError, match="training sequence"):
        SyntheticConfig(num_sequences=3, val_sequences=1, test_sequences=2)
    with pytest.raises(ValueError, match="scenes"):
        SyntheticConfig(scenes=("sphere",))
    with pytest.raises(ValueError, match="amplitude_mm"):
        SurfaceConfig(distance_mm=20.0, amplitude_mm=10.0)
    config = SyntheticConfig(scenes=("tube", "across"), surface=SurfaceConfig(fold_depth=0.2))
    assert SyntheticConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown SyntheticConfig keys"):
        SyntheticConfig.from_dict({"frames": 3})


def test_prepare_synthetic_command_prints_speed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = [
        "synthetic",
        "--output",
        str(out),
        "--frames",
        "9",
        "--sequences",
        "3",
        "--test-sequences",
        "1",
        "--width",
        "32",
        "--height",
        "24",
    ]
    assert prepare_main(argv + ["--seed", "4"]) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "9 frames" in printed
    assert (out / "splits" / "gt_depths.npz").is_file()
    assert json.loads((out / "synthetic_config.json").read_text())["config"]["seed"] == 4
    assert prepare_main(argv) == 2  # exists and not empty: a clear error, exit status 2
    assert "not empty" in capsys.readouterr().err
