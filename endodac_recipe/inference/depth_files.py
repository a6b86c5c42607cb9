"""Writers for inference outputs: 16-bit depth PNG, NPY, colour-mapped previews, PLY point clouds
and side-by-side videos (input | colour-mapped depth).

Depth is in millimetres unless said otherwise. Images are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import warnings
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Literal, NamedTuple, Sequence

import av
import matplotlib
import numpy as np
from PIL import Image, PngImagePlugin

__all__ = [
    "DEFAULT_DEPTH_UNITS_PER_MM",
    "PlyData",
    "SideBySideVideoWriter",
    "choose_video_codec",
    "colorize_depth",
    "depth_to_points",
    "load_depth_png16",
    "read_ply",
    "save_depth_npy",
    "save_depth_png16",
    "save_depth_preview",
    "write_ply",
]

#: 16-bit PNG depth code = round(depth_mm · 100): 0.01 mm steps, up to 655.35 mm, which covers
#: every endoscopic data set here (SCARED/Hamlyn caps 150 mm, EDaM saturates at 300 mm). 0 = no depth.
DEFAULT_DEPTH_UNITS_PER_MM = 100.0
_PNG_SCALE_KEY = "depth_units_per_mm"
_UINT16_MAX = 65535


def _depth_2d(depth: np.ndarray, name: str = "depth") -> np.ndarray:
    arr = np.asarray(depth)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) map, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


# ----------------------------------------------------------------------------------------------
# Depth maps
# ----------------------------------------------------------------------------------------------


def save_depth_png16(path: str | Path, depth_mm: np.ndarray, scale: float = DEFAULT_DEPTH_UNITS_PER_MM) -> None:
    """Write depth as a single-channel 16-bit PNG: code = round(depth_mm · scale).

    The scale (codes per mm) is stored in the PNG text chunk ``depth_units_per_mm`` so that
    :func:`load_depth_png16` inverts it. Code 0 means "no depth" (NaN, inf or ≤ 0 input); a valid
    depth too small to reach code 1 is written as 1, and depths above 65535/scale mm are clipped
    to 65535 with a warning.

    Args:
        path: output ``.png`` file.
        depth_mm: (H, W) depth in mm.
        scale: codes per millimetre (default 100: 0.01 mm resolution, 655.35 mm range).
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of codes per mm, got {scale}")
    d = _depth_2d(depth_mm, "depth_mm")
    valid = np.isfinite(d) & (d > 0)
    code = np.zeros(d.shape, dtype=np.float64)
    code[valid] = np.rint(d[valid] * scale)
    n_clipped = int(np.count_nonzero(code > _UINT16_MAX))
    if n_clipped:
        warnings.warn(
            f"{n_clipped} pixels deeper than {_UINT16_MAX / scale:g} mm were clipped in {path}; "
            "lower `scale` to keep them",
            stacklevel=2,
        )
    code[valid] = np.clip(code[valid], 1, _UINT16_MAX)
    info = PngImagePlugin.PngInfo()
    info.add_text(_PNG_SCALE_KEY, repr(float(scale)))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(code.astype(np.uint16)).save(path, format="PNG", pnginfo=info)


def load_depth_png16(path: str | Path, scale: float | None = None) -> np.ndarray:
    """Read a depth PNG written by :func:`save_depth_png16`.

    Args:
        path: the PNG.
        scale: codes per mm; by default the value stored in the file (an error if absent).

    Returns:
        (H, W) float32 depth in mm; 0 where no depth was written. Round trip error ≤ 0.5/scale mm.
    """
    with Image.open(path) as im:
        stored = im.text.get(_PNG_SCALE_KEY) if hasattr(im, "text") else None
        code = np.array(im)
    if code.ndim != 2 or code.dtype.kind not in "iu":
        raise ValueError(f"{path}: expected a single-channel 16-bit PNG, got array {code.shape} {code.dtype}")
    if scale is None:
        if stored is None:
            raise ValueError(f"{path} has no '{_PNG_SCALE_KEY}' text chunk; pass scale= (codes per mm) explicitly")
        scale = float(stored)
    return (code.astype(np.float64) / scale).astype(np.float32)


def save_depth_npy(path: str | Path, depth_mm: np.ndarray) -> None:
    """Write depth (H, W) in mm as float32 ``.npy`` (NaN kept for missing depth)."""
    d = _depth_2d(depth_mm, "depth_mm")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.save(path, d.astype(np.float32))


def colorize_depth(
    values: np.ndarray,
    *,
    kind: Literal["depth", "disparity"] = "depth",
    cmap: str = "magma",
    vmin: float | None = None,
    vmax: float | None = None,
    percentile: float = 95.0,
) -> np.ndarray:
    """Colour-map a depth or disparity map for display (monodepth2's preview convention).

    Depth is shown as inverse depth, so near is bright. The display range runs from the smallest
    valid disparity to its ``percentile``-th percentile, unless ``vmin`` / ``vmax`` are given
    (in the units of ``values``: fix them for a whole video to avoid flicker). Invalid pixels
    (NaN, inf, ≤ 0) are black.

    Args:
        values: (H, W) depth (any unit) or disparity.
        kind: what ``values`` holds.
        cmap: a Matplotlib colormap name.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    if kind not in ("depth", "disparity"):
        raise ValueError(f"kind must be 'depth' or 'disparity', got {kind!r}")
    try:
        colormap = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise ValueError(f"unknown Matplotlib colormap {cmap!r}") from exc
    v = _depth_2d(values, "values")
    valid = np.isfinite(v) & (v > 0)
    disp = np.zeros_like(v)
    disp[valid] = 1.0 / v[valid] if kind == "depth" else v[valid]
    # Limits in disparity units; a depth limit maps to the opposite disparity limit.
    lo = hi = None
    if kind == "depth":
        lo = None if vmax is None else 1.0 / vmax
        hi = None if vmin is None else 1.0 / vmin
    else:
        lo, hi = vmin, vmax
    out = np.zeros(v.shape + (3,), dtype=np.uint8)
    if not valid.any():
        return out
    dv = disp[valid]
    lo = float(dv.min()) if lo is None else float(lo)
    hi = float(np.percentile(dv, percentile)) if hi is None else float(hi)
    if hi <= lo:
        hi = lo + max(abs(lo), 1.0) * 1e-6
    norm = np.clip((dv - lo) / (hi - lo), 0.0, 1.0)
    out[valid] = (colormap(norm)[:, :3] * 255.0 + 0.5).astype(np.uint8)
    return out


def save_depth_preview(path: str | Path, values: np.ndarray, **colorize_kwargs: object) -> None:
    """Write :func:`colorize_depth` of ``values`` as an RGB PNG (or any format PIL infers from the suffix)."""
    rgb = colorize_depth(values, **colorize_kwargs)  # type: ignore[arg-type]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)


# ----------------------------------------------------------------------------------------------
# Point clouds
# ----------------------------------------------------------------------------------------------


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project every pixel: X = depth · K⁻¹ [u, v, 1]ᵀ (paper Eq. 1 inverted).

    Pixel (row v, column u) has coordinates (u, v) with the origin at the centre of the top-left
    pixel, as in the training back-projection (monodepth2 ``BackprojectDepth``).

    Args:
        depth: (H, W) depth (mm; any unit, the points share it). Invalid pixels give invalid points:
            filter with ``np.isfinite(depth) & (depth > 0)`` flattened in row-major order.
        K: (3, 3) or (4, 4) pixel intrinsics for an image of exactly H × W pixels.

    Returns:
        (H·W, 3) float64 camera-frame points, row-major pixel order.
    """
    d = _depth_2d(depth)
    k = np.asarray(K, dtype=np.float64)
    if k.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"K: expected a (3, 3) or (4, 4) pixel intrinsics matrix, got {k.shape}")
    h, w = d.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    pix = np.stack([u.reshape(-1), v.reshape(-1), np.ones(h * w)], axis=0)  # (3, H·W)
    rays = np.linalg.inv(k[:3, :3]) @ pix
    return (rays * d.reshape(1, -1)).T


class PlyData(NamedTuple):
    """Vertices of a point cloud: points (N, 3) float32 and colours (N, 3) uint8 or None."""

    points: np.ndarray
    colors: np.ndarray | None


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY point cloud (float x, y, z; uchar red, green, blue).

    Args:
        points: (N, 3) finite coordinates (written as float32).
        colors: optional (N, 3) uint8 RGB.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or inf; drop pixels without valid depth before writing the PLY")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != p.shape:
            raise ValueError(f"colors: expected {p.shape} like points, got {c.shape}")
        if c.dtype != np.uint8:
            raise TypeError(
                f"colors must be uint8 RGB, got {c.dtype}; convert with (rgb * 255).round().astype(np.uint8)"
            )
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(p.shape[0], dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = p[:, 0], p[:, 1], p[:, 2]
    if c is not None:
        vertex["red"], vertex["green"], vertex["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by endodac_recipe",
        f"element vertex {p.shape[0]}",
    ]
    header += ["property float x", "property float y", "property float z"]
    if c is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())


def read_ply(path: str | Path) -> PlyData:
    """Read a vertex-only PLY (binary little-endian or ASCII) with x, y, z and optional red, green, blue."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file (no 'ply' magic line)")
        fmt, n_vertex, props, elements = None, 0, [], []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            tok = line.decode("ascii", errors="replace").split()
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok[0] == "end_header":
                break
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append(tok[1])
                if tok[1] == "vertex":
                    n_vertex = int(tok[2])
            elif tok[0] == "property" and elements and elements[-1] == "vertex":
                if tok[1] == "list" or tok[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unsupported vertex property {' '.join(tok[1:])}")
                props.append((tok[2], _PLY_TYPES[tok[1]]))
        if elements != ["vertex"]:
            raise ValueError(f"{path}: only vertex-only point clouds are supported, found elements {elements}")
        names = [n for n, _ in props]
        if names[:3] != ["x", "y", "z"]:
            raise ValueError(f"{path}: vertex properties must start with x, y, z, got {names}")
        if fmt == "binary_little_endian":
            dtype = np.dtype([(n, "<" + t) for n, t in props])
            data = np.frombuffer(f.read(dtype.itemsize * n_vertex), dtype=dtype, count=n_vertex)
        elif fmt == "ascii":
            table = np.loadtxt(f, ndmin=2, max_rows=n_vertex) if n_vertex else np.zeros((0, len(props)))
            data = np.empty(n_vertex, dtype=[(n, t) for n, t in props])
            for j, n in enumerate(names):
                data[n] = table[:, j]
        else:
            raise ValueError(f"{path}: unsupported PLY format {fmt!r} (binary_little_endian or ascii)")
    points = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float32)
    colors = None
    if all(n in names for n in ("red", "green", "blue")):
        colors = np.stack([data["red"], data["green"], data["blue"]], axis=1).astype(np.uint8)
    return PlyData(points, colors)


# ----------------------------------------------------------------------------------------------
# Video
# ----------------------------------------------------------------------------------------------

_CODEC_PREFERENCE: dict[str, tuple[str, ...]] = {
    ".mp4": ("libx264", "h264", "mpeg4"),
    ".mkv": ("libx264", "h264", "ffv1", "mpeg4"),
    ".mov": ("libx264", "h264", "mpeg4"),
    ".avi": ("mpeg4", "mjpeg"),
}


def choose_video_codec(path: str | Path, preferred: Sequence[str] | None = None) -> str:
    """The first encoder PyAV has among ``preferred`` (by default chosen from the file suffix)."""
    suffix = Path(path).suffix.lower()
    candidates = tuple(preferred) if preferred is not None else _CODEC_PREFERENCE.get(suffix)
    if candidates is None:
        raise ValueError(f"unsupported video suffix {suffix!r}; use one of {sorted(_CODEC_PREFERENCE)}")
    for name in candidates:
        try:
            av.codec.Codec(name, "w")
        except Exception:  # PyAV raises UnknownCodecError (a ValueError) or FFmpeg errors
            continue
        return name
    raise RuntimeError(f"none of the encoders {list(candidates)} is available in this PyAV/FFmpeg build")


class SideBySideVideoWriter:
    """Writes frames showing the input and its colour-mapped depth side by side.

    Each written frame is (H, 2·W, 3): the RGB input on the left, :func:`colorize_depth` of the
    depth, resized to H × W, on the right (odd sizes are padded by one black pixel for yuv420p).

    Use as a context manager::

        with SideBySideVideoWriter("out.mp4", fps=25) as video:
            video.write(rgb, depth)
    """

    def __init__(
        self,
        path: str | Path,
        fps: float = 25.0,
        *,
        codec: str | None = None,
        kind: Literal["depth", "disparity"] = "depth",
        cmap: str = "magma",
        vmin: float | None = None,
        vmax: float | None = None,
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.codec = codec or choose_video_codec(self.path)
        self.fps = Fraction(fps).limit_denominator(1001)
        self._colorize = dict(kind=kind, cmap=cmap, vmin=vmin, vmax=vmax)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w")
        self._stream: av.video.stream.VideoStream | None = None
        self._size: tuple[int, int] | None = None  # (H, W) of the input frames
        self.n_frames = 0

    def write(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Append one frame: ``rgb`` (H, W, 3) uint8 and ``depth`` (h, w) of any resolution."""
        if self._container is None:
            raise RuntimeError("the video writer is closed")
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"rgb: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
        h, w = img.shape[:2]
        if self._size is None:
            self._size = (h, w)
            stream = self._container.add_stream(self.codec, rate=self.fps)
            stream.width, stream.height = 2 * w + (2 * w) % 2, h + h % 2
            stream.pix_fmt = "yuv420p"
            self._stream = stream
        elif self._size != (h, w):
            raise ValueError(f"all frames must have the same size: first was {self._size}, this one {(h, w)}")
        colour = colorize_depth(depth, **self._colorize)  # type: ignore[arg-type]
        if colour.shape[:2] != (h, w):
            colour = np.asarray(Image.fromarray(colour).resize((w, h), Image.Resampling.BILINEAR))
        canvas = np.zeros((self._stream.height, self._stream.width, 3), dtype=np.uint8)
        canvas[:h, :w] = img
        canvas[:h, w : 2 * w] = colour
        frame = av.VideoFrame.from_ndarray(canvas, format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.n_frames += 1

    def close(self) -> None:
        """Flush the encoder and close the file (idempotent)."""
        if self._container is None:
            return
        if self._stream is not None:
            for packet in self._stream.encode(None):
                self._container.mux(packet)
        self._container.close()
        self._container = None

    def __enter__(self) -> SideBySideVideoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
