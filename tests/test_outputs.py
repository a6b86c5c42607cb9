"""Tests of endodac_recipe.inference.depth_files: round trips, independent geometry, decodable video."""

from __future__ import annotations

import av
import numpy as np
import pytest
from PIL import Image

from endodac_recipe.inference.depth_files import (
    DEFAULT_DEPTH_UNITS_PER_MM,
    SideBySideVideoWriter,
    choose_video_codec,
    colorize_depth,
    depth_to_points,
    load_depth_png16,
    read_ply,
    save_depth_npy,
    save_depth_png16,
    save_depth_preview,
    write_ply,
)


def test_png16_round_trip_within_quantisation(tmp_path) -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 300.0, size=(9, 11))
    depth[0, 0], depth[0, 1], depth[0, 2] = np.nan, 0.0, -3.0  # no depth
    depth[1, 0] = 1e-4  # valid but below one code: kept valid
    path = tmp_path / "d.png"
    save_depth_png16(path, depth)
    with Image.open(path) as im:
        assert im.mode == "I;16"
        raw = np.array(im)
    assert raw.dtype == np.uint16
    assert raw[1, 0] == 1 and np.all(raw[0, :3] == 0)
    back = load_depth_png16(path)
    assert back.dtype == np.float32 and back.shape == depth.shape
    ok = np.isfinite(depth) & (depth >= 0.01)
    assert np.max(np.abs(back[ok] - depth[ok])) <= 0.5 / DEFAULT_DEPTH_UNITS_PER_MM + 1e-5
    assert np.all(back[0, :3] == 0.0)

    near = np.where(ok, depth * 0.8, 0.0)  # 256 codes per mm reach 255.99 mm
    save_depth_png16(path, near, scale=256.0)  # scale stored in the file, read back without passing it
    assert np.max(np.abs(load_depth_png16(path)[ok] - near[ok])) <= 0.5 / 256 + 1e-5


def test_png16_clipping_and_missing_scale(tmp_path) -> None:
    with pytest.warns(UserWarning, match="clipped"):
        save_depth_png16(tmp_path / "far.png", np.array([[1000.0, 10.0]]))
    np.testing.assert_allclose(load_depth_png16(tmp_path / "far.png"), [[655.35, 10.0]], rtol=1e-6)
    Image.fromarray(np.array([[100, 200]], dtype=np.uint16)).save(tmp_path / "plain.png")
    with pytest.raises(ValueError, match="scale="):
        load_depth_png16(tmp_path / "plain.png")
    np.testing.assert_allclose(load_depth_png16(tmp_path / "plain.png", scale=100.0), [[1.0, 2.0]])
    with pytest.raises(ValueError, match="positive"):
        save_depth_png16(tmp_path / "x.png", np.ones((2, 2)), scale=0.0)


def test_npy_round_trip(tmp_path) -> None:
    depth = np.array([[1.5, np.nan], [100.0, 42.25]])
    save_depth_npy(tmp_path / "d.npy", depth)
    back = np.load(tmp_path / "d.npy")
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, depth.astype(np.float32))


def test_colorize_shape_order_and_invalid() -> None:
    depth = np.tile(np.linspace(10.0, 100.0, 8), (3, 1))
    depth[0, 0] = np.nan
    rgb = colorize_depth(depth)
    assert rgb.shape == (3, 8, 3) and rgb.dtype == np.uint8
    assert np.all(rgb[0, 0] == 0)  # invalid is black
    brightness = rgb[1].astype(int).sum(axis=1)
    assert brightness[0] > brightness[-1]  # near is bright with magma on inverse depth
    # Fixed limits give a pixel the same colour whatever else is in the frame.
    a = colorize_depth(depth, vmin=10.0, vmax=100.0)
    b = colorize_depth(depth * np.r_[1.0, 1.0, 0.5][:, None], vmin=10.0, vmax=100.0)
    np.testing.assert_array_equal(a[:2], b[:2])
    disp = colorize_depth(1.0 / depth, kind="disparity", cmap="viridis")
    assert disp.shape == (3, 8, 3)
    with pytest.raises(ValueError, match="colormap"):
        colorize_depth(depth, cmap="no-such-map")


def test_preview_png(tmp_path) -> None:
    save_depth_preview(tmp_path / "p.png", np.full((4, 5), 20.0))
    with Image.open(tmp_path / "p.png") as im:
        assert im.mode == "RGB" and im.size == (5, 4)


def test_depth_to_points_by_hand() -> None:
    fx, fy, cx, cy = 2.0, 4.0, 1.0, 0.5
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    depth = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    pts = depth_to_points(depth, k)
    assert pts.shape == (6, 3)
    # pixel (row 1, column 2): u = 2, v = 1, z = 6
    np.testing.assert_allclose(pts[5], [(2 - cx) * 6 / fx, (1 - cy) * 6 / fy, 6.0])
    np.testing.assert_allclose(pts[0], [(0 - cx) * 1 / fx, (0 - cy) * 1 / fy, 1.0])
    k4 = np.eye(4)
    k4[:3, :3] = k
    np.testing.assert_allclose(depth_to_points(depth, k4), pts)
    # Projecting the points gives back the pixel grid.
    proj = (k @ pts.T).T
    uv = proj[:, :2] / proj[:, 2:]
    v, u = np.mgrid[0:2, 0:3]
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], axis=1), atol=1e-12)
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_points(depth, np.eye(2))


def test_ply_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3)) * 30
    cols = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    write_ply(tmp_path / "c.ply", pts, cols)
    head = (tmp_path / "c.ply").read_bytes()[:200]
    assert b"format binary_little_endian 1.0" in head and b"element vertex 50" in head
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back.points, pts.astype(np.float32))
    np.testing.assert_array_equal(back.colors, cols)
    write_ply(tmp_path / "n.ply", pts)
    assert read_ply(tmp_path / "n.ply").colors is None
    with pytest.raises(ValueError, match="NaN"):
        write_ply(tmp_path / "bad.ply", np.full((2, 3), np.nan))
    with pytest.raises(TypeError, match="uint8"):
        write_ply(tmp_path / "bad.ply", pts, cols.astype(np.float32))


def test_read_ascii_ply(tmp_path) -> None:
    text = (
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        "1 2 3 255 0 10\n-1.5 0 4 0 128 255\n"
    )
    (tmp_path / "a.ply").write_text(text)
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(back.points, [[1, 2, 3], [-1.5, 0, 4]])
    np.testing.assert_array_equal(back.colors, [[255, 0, 10], [0, 128, 255]])
    (tmp_path / "mesh.ply").write_text(
        text.replace("end_header", "element face 0\nproperty list uchar int v\nend_header")
    )
    with pytest.raises(ValueError, match="vertex-only"):
        read_ply(tmp_path / "mesh.ply")


def test_side_by_side_video_is_readable(tmp_path) -> None:
    path = tmp_path / "sbs.mp4"
    n, h, w = 6, 23, 30  # odd height: padded for yuv420p
    with SideBySideVideoWriter(path, fps=12.0) as video:
        for i in range(n):
            rgb = np.full((h, w, 3), 40 * i, dtype=np.uint8)
            video.write(rgb, np.full((8, 10), 10.0 + i))
        with pytest.raises(ValueError, match="same size"):
            video.write(np.zeros((h + 2, w, 3), dtype=np.uint8), np.ones((8, 10)))
    assert video.n_frames == n
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(frames) == n
    assert frames[0].shape == (h + 1, 2 * w, 3)
    for i, f in enumerate(frames):  # lossy codec: the left half is close to the input's grey level
        assert abs(float(f[:h, : w - 2].mean()) - 40 * i) < 12


def test_video_codec_choice() -> None:
    assert choose_video_codec("x.mp4") in ("libx264", "h264", "mpeg4")
    assert choose_video_codec("x.avi", preferred=["no-such-codec", "mjpeg"]) == "mjpeg"
    with pytest.raises(ValueError, match="suffix"):
        choose_video_codec("x.gif")
    with pytest.raises(RuntimeError, match="available"):
        choose_video_codec("x.mp4", preferred=["no-such-codec"])
