"""Camera geometry for self-supervised depth: back-projection, projection, poses and warping.

Pure functions, no state: every function checks the shapes of its inputs at entry and names
the offending argument. The conventions are the EndoDAC ones (BeileiCui/EndoDAC ``utils/layers.py``,
``trainer_end_to_end.py``):

- Pixel ``(u, v)`` = (column, row) in pixels of the image the depth belongs to, with the centre
  of the top-left pixel at (0, 0).
- Sampling grids are normalised by ``(W - 1, H - 1)`` to [-1, 1], i.e. the
  ``grid_sample(..., align_corners=True)`` convention, and sampled with border padding.
- Intrinsics ``K`` and poses ``T`` are 4x4 homogeneous matrices, batched: (B, 4, 4).
- Depth is in the network's own units (the recipe is scale-ambiguous; evaluation rescales by the
  median), not millimetres.
- A dense 2-D flow (B, 2, H, W) stores the **row (y)** offset in channel 0 and the **column (x)**
  offset in channel 1, in full-resolution pixels.
- Everything runs in at least float32, also under reduced-precision autocast: pixel coordinates
  of a few hundred need more than bfloat16's 8 bits of mantissa (:func:`full_precision`).

The reprojection is the paper's equation (3): ``z' p' = K R K^-1 z p + K t``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple, ParamSpec, TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "OcclusionResult",
    "WarpResult",
    "axis_angle_to_matrix",
    "backproject",
    "check_shape",
    "disp_to_depth",
    "flow_warp",
    "full_precision",
    "image_pyramid",
    "intrinsics_matrix",
    "invert_intrinsics",
    "occlusion_mask_from_flow",
    "pixel_coordinates",
    "project",
    "transformation_from_parameters",
    "translation_matrix",
    "warp_image",
]

_EPS = 1e-7
_REDUCED = (torch.float16, torch.bfloat16)

_P = ParamSpec("_P")
_R = TypeVar("_R")


def full_precision(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Run ``fn`` with autocast off and its float16 / bfloat16 tensor arguments cast to float32.

    float32 and float64 inputs are left as they are, so results are float32 or float64.
    """

    def upcast(value: object) -> object:
        return value.float() if isinstance(value, Tensor) and value.dtype in _REDUCED else value

    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, Tensor)]
        device_type = tensors[0].device.type if tensors else "cpu"
        with torch.autocast(device_type=device_type, enabled=False):
            return fn(*(upcast(a) for a in args), **{k: upcast(v) for k, v in kwargs.items()})  # type: ignore[arg-type]

    return wrapper


def check_shape(tensor: Tensor, name: str, pattern: Sequence[str | int]) -> tuple[int, ...]:
    """Check that ``tensor`` matches a shape pattern and return its shape as a tuple.

    ``pattern`` holds one entry per dimension: an int is a required size, a string names a free
    size; a name used twice must have the same size both times. Example:
    ``b, _, _ = check_shape(K, "K", ("B", 4, 4))``.

    Raises:
        TypeError: ``tensor`` is not a tensor.
        ValueError: the number of dimensions or a size does not match.
    """
    if not isinstance(tensor, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    expected = "(" + ", ".join(str(p) for p in pattern) + ")"
    if tensor.ndim != len(pattern):
        raise ValueError(
            f"{name} must have shape {expected}, got {tuple(tensor.shape)} "
            f"({tensor.ndim} dimensions instead of {len(pattern)})"
        )
    sizes: dict[str, int] = {}
    for dim, (want, got) in enumerate(zip(pattern, tensor.shape)):
        if isinstance(want, int):
            if got != want:
                raise ValueError(
                    f"{name} must have shape {expected}, got {tuple(tensor.shape)} "
                    f"(dimension {dim} is {got}, expected {want})"
                )
        elif want in sizes and sizes[want] != got:
            raise ValueError(
                f"{name} must have shape {expected}, got {tuple(tensor.shape)} "
                f"(dimension {want} is both {sizes[want]} and {got})"
            )
        else:
            sizes[want] = got
    return tuple(tensor.shape)


def _check_same(name_a: str, size_a: int, name_b: str, size_b: int, what: str) -> None:
    if size_a != size_b:
        raise ValueError(f"{name_a} and {name_b} disagree on {what}: {size_a} vs {size_b}")


def _check_image_size(height: int, width: int) -> None:
    if height < 2 or width < 2:
        raise ValueError(
            f"height and width must be at least 2 pixels (the grid is normalised by W-1, H-1), got {height}x{width}"
        )


def disp_to_depth(disp: Tensor, min_depth: float = 0.1, max_depth: float = 150.0) -> tuple[Tensor, Tensor]:
    """Map a sigmoid disparity to a bounded inverse depth and depth (monodepth2 parameterisation).

    ``scaled_disp = 1/max_depth + (1/min_depth - 1/max_depth) * disp`` and
    ``depth = 1 / scaled_disp``, so ``disp`` in [0, 1] gives depth in [min_depth, max_depth].

    Args:
        disp: sigmoid output of the depth network, any shape, typically (B, 1, H, W).
        min_depth: depth for ``disp = 1`` (network units; EndoDAC uses 0.1).
        max_depth: depth for ``disp = 0`` (EndoDAC uses 150).

    Returns:
        ``(scaled_disp, depth)``, both of the shape of ``disp``.
    """
    if not isinstance(disp, Tensor):
        raise TypeError(f"disp must be a torch.Tensor, got {type(disp).__name__}")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def pixel_coordinates(
    height: int, width: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Homogeneous pixel coordinates of an image, row-major: (3, H*W) rows ``u`` (column), ``v`` (row), 1."""
    _check_image_size(height, width)
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=0)


@full_precision
def backproject(depth: Tensor, inv_K: Tensor) -> Tensor:
    """Lift every pixel to a 3-D camera point: ``X = z K^-1 [u, v, 1]^T`` (homogeneous).

    Args:
        depth: (B, 1, H, W) depth per pixel.
        inv_K: (B, 4, 4) inverse intrinsics for this resolution; only its upper-left 3x3 is used.

    Returns:
        (B, 4, H*W) homogeneous camera points (last row 1), pixels in row-major order.
    """
    b, _, h, w = check_shape(depth, "depth", ("B", 1, "H", "W"))
    b_k = check_shape(inv_K, "inv_K", ("B", 4, 4))[0]
    _check_same("depth", b, "inv_K", b_k, "the batch size")
    pixels = pixel_coordinates(h, w, device=depth.device, dtype=depth.dtype)
    rays = inv_K[:, :3, :3].to(depth.dtype) @ pixels  # (B, 3, N)
    points = depth.reshape(b, 1, h * w) * rays
    return torch.cat([points, torch.ones_like(points[:, :1])], dim=1)


def _project_pixels(points: Tensor, K: Tensor, T: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """(B, 2, N) pixel coordinates and (B, 1, N) depth of ``points`` seen by camera ``K T``."""
    b, _, n = check_shape(points, "points", ("B", 4, "N"))
    b_k = check_shape(K, "K", ("B", 4, 4))[0]
    b_t = check_shape(T, "T", ("B", 4, 4))[0]
    _check_same("points", b, "K", b_k, "the batch size")
    _check_same("points", b, "T", b_t, "the batch size")
    camera = (K @ T)[:, :3, :] @ points  # (B, 3, N)
    z = camera[:, 2:3]
    return camera[:, :2] / (z + eps), z


def _normalise_pixels(pixels: Tensor, height: int, width: int) -> Tensor:
    """(B, 2, N) pixels (u, v) -> (B, H, W, 2) grid in [-1, 1], align_corners=True convention."""
    scale = pixels.new_tensor([width - 1, height - 1]).view(1, 2, 1)
    grid = (pixels / scale - 0.5) * 2.0
    return grid.reshape(pixels.shape[0], 2, height, width).permute(0, 2, 3, 1)


@full_precision
def project(points: Tensor, K: Tensor, T: Tensor, height: int, width: int, eps: float = _EPS) -> Tensor:
    """Project 3-D points into the camera ``K T`` and normalise for ``grid_sample``.

    ``p' ~ K T X``; ``u' = x/(z + eps)``, ``v' = y/(z + eps)``, then
    ``grid = 2 (u'/(W-1), v'/(H-1)) - 1`` (``align_corners=True``).

    Args:
        points: (B, 4, N) homogeneous points with ``N = height * width`` (row-major pixels of the
            target image, as returned by :func:`backproject`).
        K: (B, 4, 4) intrinsics of the camera projected into.
        T: (B, 4, 4) transform from the points' frame to that camera.
        height, width: H and W of the target pixel grid.
        eps: added to z before dividing, as the reference.

    Returns:
        (B, H, W, 2) sampling grid, last dimension (x, y) in [-1, 1] when inside the image.
    """
    _check_image_size(height, width)
    n = check_shape(points, "points", ("B", 4, "N"))[2]
    if n != height * width:
        raise ValueError(f"points has N={n} points but height*width={height}*{width}={height * width}")
    pixels, _ = _project_pixels(points, K, T, eps)
    return _normalise_pixels(pixels, height, width)


def _skew(v: Tensor) -> Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrix [v]_x."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], dim=-1),
            torch.stack([z, zero, -x], dim=-1),
            torch.stack([-y, x, zero], dim=-1),
        ],
        dim=-2,
    )


def _as_batch_of_vectors(vec: Tensor, name: str) -> Tensor:
    if not isinstance(vec, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(vec).__name__}")
    if vec.ndim == 3:
        check_shape(vec, name, ("B", 1, 3))
    else:
        check_shape(vec, name, ("B", 3))
    return vec.reshape(vec.shape[0], 3)


def _homogeneous(rotation: Tensor) -> Tensor:
    """(B, 3, 3) -> (B, 4, 4) with a 1 in the corner; out of place so autograd keeps working."""
    corner = rotation.new_zeros(4, 4)
    corner[3, 3] = 1.0
    return F.pad(rotation, (0, 1, 0, 1)) + corner


@full_precision
def axis_angle_to_matrix(axisangle: Tensor) -> Tensor:
    """Rodrigues' formula: rotation of angle ``|w|`` about axis ``w/|w|``, as a 4x4 matrix.

    ``R = cos(a) I + sin(a) [k]_x + (1 - cos(a)) k k^T`` with ``a = |w|``, ``k = w / (a + 1e-7)``
    (the reference's guard, so ``w = 0`` gives the identity).

    Args:
        axisangle: (B, 3) or (B, 1, 3) axis-angle vectors, radians.

    Returns:
        (B, 4, 4) homogeneous rotation matrices.
    """
    vec = _as_batch_of_vectors(axisangle, "axisangle")
    angle = torch.linalg.vector_norm(vec, dim=-1, keepdim=True)  # (B, 1)
    axis = vec / (angle + _EPS)
    cos = torch.cos(angle).unsqueeze(-1)
    sin = torch.sin(angle).unsqueeze(-1)
    eye = torch.eye(3, device=vec.device, dtype=vec.dtype)
    outer = axis.unsqueeze(-1) * axis.unsqueeze(-2)
    rotation = cos * eye + sin * _skew(axis) + (1.0 - cos) * outer
    return _homogeneous(rotation)


@full_precision
def translation_matrix(translation: Tensor) -> Tensor:
    """(B, 3) or (B, 1, 3) translation -> (B, 4, 4) homogeneous translation matrix."""
    t = _as_batch_of_vectors(translation, "translation")
    eye = torch.eye(4, device=t.device, dtype=t.dtype).expand(t.shape[0], 4, 4)
    return eye + F.pad(t.unsqueeze(-1), (3, 0, 0, 1))


@full_precision
def transformation_from_parameters(axisangle: Tensor, translation: Tensor, invert: bool = False) -> Tensor:
    """Pose network output -> 4x4 transform ``M = T(t) R(w)`` (rotate, then translate).

    With ``invert=True`` returns the inverse, ``R^T T(-t)``. EndoDAC never inverts (``trainer_end_to_end.py``):
    ``cam_T_cam(0 -> f) = M(axisangle, translation)`` for both source frames.

    Args:
        axisangle: (B, 3) or (B, 1, 3) axis-angle (radians).
        translation: (B, 3) or (B, 1, 3) translation (network depth units).
        invert: return the inverse transform.

    Returns:
        (B, 4, 4) transform.
    """
    rotation = axis_angle_to_matrix(axisangle)
    t = _as_batch_of_vectors(translation, "translation")
    _check_same("axisangle", rotation.shape[0], "translation", t.shape[0], "the batch size")
    if invert:
        return rotation.transpose(1, 2) @ translation_matrix(-t)
    return translation_matrix(t) @ rotation


@full_precision
def intrinsics_matrix(focal: Tensor, principal: Tensor) -> Tensor:
    """Build 4x4 intrinsics from focal lengths and principal point, in pixels.

    Args:
        focal: (B, 2) ``(fx, fy)``.
        principal: (B, 2) ``(cx, cy)``.

    Returns:
        (B, 4, 4) ``[[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]``.
    """
    b = check_shape(focal, "focal", ("B", 2))[0]
    b_p = check_shape(principal, "principal", ("B", 2))[0]
    _check_same("focal", b, "principal", b_p, "the batch size")
    top = torch.cat([torch.diag_embed(focal), principal.unsqueeze(-1)], dim=-1)  # (B, 2, 3)
    return _homogeneous(F.pad(top, (0, 0, 0, 1)) + F.pad(top.new_ones(1, 1), (2, 0, 2, 0)))


def image_pyramid(image: Tensor, num_scales: int) -> tuple[Tensor, ...]:
    """color(0, s) for s = 0..S-1: each scale halves the previous one with an antialiased bilinear filter.

    (B, C, H, W) → S tensors (B, C, H/2^s, W/2^s). The reference resamples each scale from the previous
    one with PIL's LANCZOS; an antialiased bilinear filter is the tensor-side equivalent used here.
    """
    levels = [image]
    h, w = image.shape[-2:]
    for s in range(1, num_scales):
        levels.append(
            F.interpolate(levels[-1], size=(h // 2**s, w // 2**s), mode="bilinear", antialias=True, align_corners=False)
        )
    return tuple(levels)


@full_precision
def invert_intrinsics(K: Tensor) -> Tensor:
    """Closed-form inverse of pinhole intrinsics (exact, and safe under reduced-precision autocast).

    ``K^-1 = [[1/fx, 0, -cx/fx], [0, 1/fy, -cy/fy], [0, 0, 1]]`` in a 4x4 identity.

    Args:
        K: (B, 4, 4) intrinsics with zero skew, as built by :func:`intrinsics_matrix`.

    Returns:
        (B, 4, 4) inverse.
    """
    check_shape(K, "K", ("B", 4, 4))
    focal = torch.stack([K[:, 0, 0], K[:, 1, 1]], dim=-1)
    principal = torch.stack([K[:, 0, 2], K[:, 1, 2]], dim=-1)
    return intrinsics_matrix(1.0 / focal, -principal / focal)


def _check_image_and_map(
    image: Tensor, image_name: str, per_pixel: Tensor, map_name: str, channels: int, hint: str
) -> tuple[int, int, int]:
    """Check an image (B, C, H, W) and a per-pixel map (B, channels, H, W) on the same grid."""
    b, _, h, w = check_shape(image, image_name, ("B", "C", "H", "W"))
    b_m, _, h_m, w_m = check_shape(per_pixel, map_name, ("B", channels, "H", "W"))
    _check_same(image_name, b, map_name, b_m, "the batch size")
    if (h, w) != (h_m, w_m):
        raise ValueError(f"{image_name} is {h}x{w} but {map_name} is {h_m}x{w_m}; {hint}")
    return b, h, w


def _sample(image: Tensor, grid: Tensor) -> Tensor:
    """Bilinear sampling with border padding in the align_corners=True convention."""
    return F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="border", align_corners=True)


class WarpResult(NamedTuple):
    """Output of :func:`warp_image`."""

    image: Tensor
    """(B, C, H, W) source resampled onto the target pixel grid."""
    valid: Tensor
    """(B, 1, H, W) 1 where the point lands inside the source image in front of the camera, else 0."""


@full_precision
def warp_image(source: Tensor, depth: Tensor, K: Tensor, inv_K: Tensor, T: Tensor) -> WarpResult:
    """Reconstruct the target from a source frame with target depth and the relative pose.

    ``I_{s->t}(p) = I_s(pi(K T z(p) K^-1 p))`` (paper eq. 3-4), bilinear ``grid_sample`` with
    border padding and ``align_corners=True`` as EndoDAC. The reference losses do not use the
    ``valid`` mask (occlusion is handled by the flow-based mask); it is returned for logging
    and the caller's choice.

    Args:
        source: (B, C, H, W) source image I_s.
        depth: (B, 1, H, W) target depth.
        K: (B, 4, 4) intrinsics at (H, W).
        inv_K: (B, 4, 4) their inverse.
        T: (B, 4, 4) transform from the target camera to the source camera.

    Returns:
        :class:`WarpResult` ``(image, valid)``.
    """
    b, h, w = _check_image_and_map(
        source, "source", depth, "depth", 1, "resize the depth (or the source) to the resolution K belongs to first"
    )
    points = backproject(depth, inv_K)
    pixels, z = _project_pixels(points, K, T, _EPS)
    grid = _normalise_pixels(pixels, h, w)
    image = _sample(source, grid)
    # a point computed to land exactly on the border pixel may be off by float error
    inside = (grid.abs() <= 1.0 + 1e-4).all(dim=-1) & (z.reshape(b, h, w) > _EPS)
    return WarpResult(image=image, valid=inside.unsqueeze(1).to(source.dtype))


def _flow_targets(flow: Tensor) -> tuple[Tensor, Tensor]:
    """(B, 2, H, W) flow -> (B, H, W) target column x and row y of every pixel."""
    _, _, h, w = flow.shape
    rows = torch.arange(h, device=flow.device, dtype=flow.dtype).view(1, h, 1)
    cols = torch.arange(w, device=flow.device, dtype=flow.dtype).view(1, 1, w)
    return cols + flow[:, 1], rows + flow[:, 0]


@full_precision
def flow_warp(image: Tensor, flow: Tensor) -> Tensor:
    """Sample an image at ``p + flow(p)`` for every pixel p (the reference's "SpatialTransformer").

    Bilinear, border padding, ``align_corners=True``.

    Args:
        image: (B, C, H, W) image to sample.
        flow: (B, 2, H, W) offsets in pixels of this resolution; channel 0 the row (y) offset,
            channel 1 the column (x) offset.

    Returns:
        (B, C, H, W) ``out(p) = image(p + flow(p))``.
    """
    _, h, w = _check_image_and_map(
        image,
        "image",
        flow,
        "flow",
        2,
        "upsample the flow to the image resolution first (its values are already full-resolution pixels)",
    )
    _check_image_size(h, w)
    x, y = _flow_targets(flow)
    grid = torch.stack([2.0 * (x / (w - 1) - 0.5), 2.0 * (y / (h - 1) - 0.5)], dim=-1)
    return _sample(image, grid)


class OcclusionResult(NamedTuple):
    """Output of :func:`occlusion_mask_from_flow`."""

    mask: Tensor
    """(B, 1, H, W) 1 where the occupancy exceeds the threshold, else 0."""
    occupancy: Tensor
    """(B, 1, H, W) summed bilinear weight that landed on each pixel."""


@full_precision
def occlusion_mask_from_flow(flow: Tensor, threshold: float = 0.95) -> OcclusionResult:
    """Occlusion mask by forward splatting (AF-SfMLearner ``get_occu_mask_backward``).

    Every pixel p is pushed to ``q = p + flow(p)`` and its unit weight is spread over the four
    pixels around q with bilinear weights; corners outside the image are dropped. The sum per
    pixel is the occupancy; pixels that nothing lands on are occluded. ``mask = occupancy > threshold``.

    Args:
        flow: (B, 2, H, W) flow in pixels, channel 0 row (y), channel 1 column (x). In the recipe
            this is the *reverse* flow (network input [target, source]).
        threshold: occupancy above which a pixel counts as visible (0.95 as the reference).

    Returns:
        :class:`OcclusionResult` ``(mask, occupancy)``; neither is detached.
    """
    b, _, h, w = check_shape(flow, "flow", ("B", 2, "H", "W"))
    x, y = (t.reshape(b, h * w) for t in _flow_targets(flow))
    x0, y0 = torch.floor(x), torch.floor(y)
    indices, weights = [], []
    for cx in (x0, x0 + 1):
        for cy in (y0, y0 + 1):
            # Non-finite flow (a diverging run) lands nowhere; the trainer reports the NaN loss.
            inside = (cx >= 0) & (cx <= w - 1) & (cy >= 0) & (cy <= h - 1)
            weight = (1 - (x - cx).abs()) * (1 - (y - cy).abs())
            weights.append(torch.where(inside, weight, torch.zeros_like(weight)))
            index = cy.clamp(0, h - 1) * w + cx.clamp(0, w - 1)
            indices.append(torch.where(inside, index, torch.zeros_like(index)).long())
    occupancy = flow.new_zeros(b, h * w).scatter_add(1, torch.cat(indices, 1), torch.cat(weights, 1))
    occupancy = occupancy.view(b, 1, h, w)
    return OcclusionResult(mask=(occupancy > threshold).to(flow.dtype), occupancy=occupancy)
