"""Diagnose self-supervision on the target endoscope with the ground truth the synthetic data has.

``python benchmarks/ssl_diagnostics.py --tables DIR [--steps N] [--json PATH]``

``DIR`` is a ``benchmarks/paper_tables.py`` output folder (its foundation is reused). The script renders
a *separate draw* of the target domain (another seed, every frame with exact depth; never the target's
test split) and trains one network at a time with the other quantities set to the truth:

* **pose with the true depth and K** (``pose_true_depth``): the Pose-Intrinsics net alone, photometric
  loss (SSIM 0.85 + L1, per-pixel minimum over t-1 and t+1, paper eq. 5) of the warp with the exact depth
  and intrinsics. Does the pose net learn the camera motion at all, in each input order and output scale?
  Reported per N steps: the cosine of the predicted to the true translation and their length ratio on
  held-out pairs of the draw, and the loss.
* **depth with the true pose and K** (``depth_true_pose``): DepthNet with DV-LoRA (decoders warm-started
  from Depth Anything's head, or random), the same loss plus EndoDAC's edge-aware smoothness, warped with
  the exact motion. Does self-supervision improve the foundation's depth on this target when the motion
  is right? Reported per N steps: Abs Rel (median-scaled and aligned) on held-out frames of the draw.
* **intrinsics with the true depth** (``intrinsics_true_depth`` in the JSON: ``pose_true_depth`` with
  ``learn_intrinsics``): the Pose-Intrinsics net alone, pose and K both learned, each pair warped with its own
  predicted K (training with learned intrinsics, paper §2), on the draw and on draws of the same domain whose
  camera turns more (``--rotation``). Under a pure translation a focal length k f with a lateral translation
  t / k warps every pixel the same way; only rotation tells them apart (Gordon et al. 2019, cited by the paper
  beside eq. 4). Reported per N steps: the percentage error of fx, fy, cx, cy on held-out pairs, the
  translation's cosine and length ratio, the loss, and each draw's measured rotation.
* **the focal landscape** (``focal_landscape``, ``--only focal``): no network. Per focal scale k, the loss of
  pairs of each draw warped with the exact depth and k fx, k fy, each pair's pose fitted to make up for it:
  the share of the motion's photometric signal a focal length off by k loses (0: not observable).

* **the photometric basin** (``pose_basin``, ``--only basin``): no network. Each pair's 6-DoF pose fitted by Adam
  from a still camera, warping with the exact depth and K: does plain descent on the photometric loss reach the true
  motion at this spacing? Once on the loss at the training resolution (what the recipe trains on: each scale's depth
  upsampled to it, monodepth2), once averaged over four image scales, the images and K downsampled to each
  (monodepth v1 / SfMLearner's multi-scale loss: a displacement of n pixels is n / 2^s at scale s). Reported: the
  loss of a still camera, of the true motion and of the fit, and the fit's translation cosine, length ratio and
  rotation beside the truth's, per spacing (``--spacings``).

Depth is in the network's units for the pose diagnostic: the exact depth times one global factor that
puts its median at 0.2, the depth of a sigmoid output of 0.5 under the recipe's 0.1-150 range, so the
translation the pose net must output is as large as in training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import torch.nn.functional as F

import dvlora
from endodac_recipe.data import ScaredDepthEvalDataset, ensure_synthetic_dataset, synthetic_domain
from endodac_recipe.foundation import read_foundation
from endodac_recipe.metrics import DepthEvaluation, DepthProtocol
from endodac_recipe.models import PoseIntrinsicsNet, apply_dvlora, load_depth_anything, warm_start_decoders
from endodac_recipe.objective import (
    disp_to_depth,
    edge_aware_smoothness,
    normalise_disparity,
    observability,
    photometric_error,
    transformation_from_parameters,
    warp_image,
)
from experiment import Triplets, load_triplets

#: The draw's seed: not the paper tables' target seed (1000), so no frame of its test split is seen here.
DRAW_SEED = 2000
NETWORK_MEDIAN_DEPTH = 0.2
#: The intrinsics diagnostic's second draw: the camera turns this many degrees per frame (the target's 0.3 x 10),
#: its sinusoids' periods shortened to ROTATED_PERIODS frames so the tilt bound (25 degrees from the rest pose)
#: does not cut the pan and tilt back to the target's: a focal length is observable only through them.
ROTATED_DRAW_DEG = 3.0
ROTATED_PERIODS = (30.0, 90.0)


def _min_reprojection(
    images: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor | list[torch.Tensor],
    transforms: list[torch.Tensor],
    scales: int = 1,
    after_warp: bool = False,
) -> torch.Tensor:
    """Per-pixel minimum over the two sources of the photometric error (paper eq. 5), averaged over the pixels;
    (B,) per triplet. With ``scales`` > 1 the mean of that over the image scales (:func:`_downsampled`: the images
    downsampled before the warp, as the training step's ``--multiscale-loss downsampled``), or with ``after_warp``
    over the full-resolution warp and target area-downsampled by 2^s (the alternative measured beside it; its pose
    learned more slowly, benchmarks/README.md).

    ``K``: one (B, 4, 4) intrinsics for both sources, or one per source (what the Pose-Intrinsics net predicts
    for each pair).
    """
    Ks = K if isinstance(K, list) else [K] * len(transforms)
    total = 0.0
    for s in range(scales):
        errors = []
        for j, (Kj, T) in enumerate(zip(Ks, transforms)):
            if after_warp:
                warped = warp_image(images[:, 1 + j], depth, Kj, torch.linalg.inv(Kj), T).image
                errors.append(photometric_error(*_downsampled(s, warped, images[:, 0], Kj)[:2]))
                continue
            source, target, d, Ksj = _downsampled(s, images[:, 1 + j], images[:, 0], depth, Kj)
            errors.append(photometric_error(warp_image(source, d, Ksj, torch.linalg.inv(Ksj), T).image, target))
        total = total + torch.cat(errors, 1).min(1).values.mean(dim=(1, 2))
    return total / scales


def _downsampled(scale: int, *images_and_K: torch.Tensor) -> list[torch.Tensor]:
    """Images (and depth) area-downsampled by 2^scale, and the (B, 4, 4) K last with its first two rows divided by
    2^scale (monodepth2's scaling of K): one scale of monodepth v1 / SfMLearner's multi-scale loss."""
    f = 2**scale
    *images, K = images_and_K
    if f == 1:
        return [*images, K]
    Ks = K.clone()
    Ks[:, :2] /= f
    return [*(F.avg_pool2d(x, f) for x in images), Ks]


def _outputs(net: PoseIntrinsicsNet, images: torch.Tensor):
    """The net's outputs for the pairs (t-k, t) and (t+k, t)."""
    return [net(images[:, 1 + j], images[:, 0], source_after_target=after) for j, after in enumerate((False, True))]


def rotation_deg_per_frame(data: Triplets, spacing: int = 1) -> float:
    """The mean rotation angle of T(t -> t+k) over the triplets, degrees, divided by the frame spacing k (the
    rotation is what makes the focal length observable)."""
    return float(observability.rotation_deg(data.T[:, 1]).double().mean()) / spacing


def intrinsics_percentage_error(K: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    """|predicted - true| / true x 100 for fx, fy, cx, cy of two (4, 4) pixel intrinsics (paper Table 3's measure)."""
    where = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}
    return {name: float(100 * abs(K[i, j] - true[i, j]) / abs(true[i, j])) for name, (i, j) in where.items()}


def focal_landscape(
    data: Triplets, scales: tuple[float, ...], steps: int = 200, pairs: int = 32, axes: str = "both"
) -> list[dict[str, Any]]:
    """How much of the motion's photometric signal a wrong focal length costs, the pose free to make up for it.

    :func:`endodac_recipe.objective.observability.focal_landscape` on ``pairs`` pairs (t, t+k) of the draw, spread
    evenly over it, with the exact depth, K and pose. Each entry carries the fit's settings (``fit``).
    """
    idx = torch.linspace(0, len(data) - 1, min(pairs, len(data))).round().long()
    landscape = observability.focal_landscape(
        data.images[idx, 0], data.images[idx, 2], data.depth[idx, None], data.K[idx], data.T[idx, 1], scales,
        steps=steps, axes=axes,
    )  # fmt: skip
    fit = {"steps": steps, "pairs": len(idx), "lr": observability.FOCAL_FIT_LR, "axes": axes}
    return [{**dataclasses.asdict(point), "fit": fit} for point in landscape]


def pose_true_depth(
    data: Triplets,
    held: Triplets,
    encoder: Optional[Path],
    order: str,
    scale: float,
    steps: int,
    lr: float,
    every: int,
    learn_intrinsics: bool = False,
    image_scales: int = 1,
    after_warp: bool = False,
) -> dict[str, Any]:
    """Train the Pose-Intrinsics net alone, warping with the exact depth; the curve of its motion.

    ``image_scales`` > 1: the loss averaged over that many image scales (:func:`_downsampled`, monodepth v1's
    multi-scale loss) instead of the training resolution's alone; ``after_warp``: the full-resolution warp
    downsampled instead (:func:`_min_reprojection`).

    The warp uses the exact K, or with ``learn_intrinsics`` the K the net predicts for each pair (training with
    learned intrinsics, paper §2), and the curve then also carries the percentage error of the mean predicted K on
    the held-out pairs (``error_pct``).
    """
    unit = NETWORK_MEDIAN_DEPTH / float(data.depth.median())
    torch.manual_seed(0)
    net = PoseIntrinsicsNet(encoder_weights=encoder, input_order=order, pose_scale=scale)
    optimizer = torch.optim.AdamW(net.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(0)
    curve, losses, start = [], [], time.perf_counter()

    def probe(step: int) -> None:
        net.eval()
        with torch.no_grad():
            outs = _outputs(net, held.images)
            predicted, true = outs[1].T[:, :3, 3], held.T[:, 1, :3, 3] * unit  # t -> t+k
            cosine = F.cosine_similarity(predicted, true, dim=1).mean()
            ratio = (predicted.norm(dim=1) / true.norm(dim=1)).median()
        curve.append({"step": step, "cosine": float(cosine), "length_ratio": float(ratio)})
        if learn_intrinsics:
            curve[-1]["error_pct"] = intrinsics_percentage_error(torch.cat([o.K for o in outs]).mean(0), held.K[0])
        net.train()

    probe(0)
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(data), (4,), generator=generator)
        x = data.images[idx]
        outs = _outputs(net, x)
        K = [o.K for o in outs] if learn_intrinsics else data.K[idx]
        loss = _min_reprojection(
            x, data.depth[idx, None] * unit, K, [o.T for o in outs], image_scales, after_warp
        ).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        if step % every == 0 or step == steps:
            probe(step)
            curve[-1]["loss"] = float(np.mean(losses[-every:]))
    result = {"order": order, "pose_scale": scale, "curve": curve, "seconds": time.perf_counter() - start}
    if image_scales > 1:
        result.update(image_scales=image_scales, after_warp=after_warp)
    return result


#: The photometric-basin fit (:func:`pose_basin`): pairs, Adam steps, and the rotation's learning rate (rad); the
#: translation's is this share of the mean true translation's length per step, so it does not depend on the units.
BASIN_PAIRS, BASIN_STEPS, BASIN_ROTATION_LR, BASIN_TRANSLATION_LR_SHARE = 16, 300, 2e-3, 2e-2
#: The image scales :func:`pose_basin` averages over with ``pyramid`` (scale s: 1 / 2^s of the frame).
BASIN_SCALES = 4


def _photometric_at_scales(source, target, depth, K, T, scales: int) -> torch.Tensor:
    """The mean photometric error of ``source`` warped with ``T`` onto ``target``, per pair (B,), averaged over
    ``scales`` image scales (:func:`_downsampled`)."""
    total = 0.0
    for s in range(scales):
        src, tgt, d, Ks = _downsampled(s, source, target, depth, K)
        total = total + photometric_error(warp_image(src, d, Ks, torch.linalg.inv(Ks), T).image, tgt).mean(
            dim=(1, 2, 3)
        )
    return total / scales


def pose_basin(data: Triplets, pyramid: bool) -> dict[str, float]:
    """Fit each of :data:`BASIN_PAIRS` evenly spread pairs (t, t+k)'s pose from a still camera by Adam on the
    photometric loss, warping with the exact depth and K (at the training resolution, or averaged over
    :data:`BASIN_SCALES` scales with ``pyramid``); the fit against the truth, scored at the training resolution."""
    idx = torch.linspace(0, len(data) - 1, min(BASIN_PAIRS, len(data))).round().long()
    target, source, depth, K, truth = data.images[idx, 0], data.images[idx, 2], data.depth[idx, None], data.K[idx], \
        data.T[idx, 1]  # fmt: skip
    scales = BASIN_SCALES if pyramid else 1

    def scored(T: torch.Tensor) -> float:
        return float(_photometric_at_scales(source, target, depth, K, T, 1).mean())

    w = torch.full((len(idx), 3), 1e-6, requires_grad=True)
    t = torch.zeros(len(idx), 3, requires_grad=True)
    length = float(truth[:, :3, 3].norm(dim=1).mean())
    optimizer = torch.optim.Adam(
        [{"params": [w], "lr": BASIN_ROTATION_LR}, {"params": [t], "lr": BASIN_TRANSLATION_LR_SHARE * length}]
    )
    for _ in range(BASIN_STEPS):
        loss = _photometric_at_scales(source, target, depth, K, transformation_from_parameters(w, t), scales).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        fit = transformation_from_parameters(w, t)
        still = torch.eye(4).expand_as(truth)
        return {
            "pyramid": pyramid,
            "pairs": len(idx),
            "steps": BASIN_STEPS,
            "loss_still": scored(still),
            "loss_truth": scored(truth),
            "loss_fit": scored(fit),
            "cosine": float(F.cosine_similarity(fit[:, :3, 3], truth[:, :3, 3], dim=1).mean()),
            "length_ratio": float((fit[:, :3, 3].norm(dim=1) / truth[:, :3, 3].norm(dim=1)).median()),
            "rotation_deg": float(observability.rotation_deg(fit).mean()),
            "true_rotation_deg": float(observability.rotation_deg(truth).mean()),
        }


def _depth_scores(model, held: Triplets) -> dict[str, float]:
    caps = ScaredDepthEvalDataset.depth_cap_mm
    median = DepthEvaluation(DepthProtocol("synthetic", "diagnostic", *caps))
    aligned = DepthEvaluation(
        DepthProtocol("synthetic", "diagnostic", *caps, median_scaling=False, scale_and_shift=True)
    )
    model.eval()
    with torch.no_grad():
        for start in range(0, len(held), 8):
            disp = model(held.images[start : start + 8, 0], mode="multiscale", scales=(0,)).disparities[0]
            scaled, _ = disp_to_depth(disp, 0.1, 150.0)
            for d, gt in zip(scaled[:, 0].numpy(), held.depth[start : start + 8].numpy()):
                median.add_frame(gt, d)
                aligned.add_frame(gt, d)
    model.train()
    return {"median_scaled": median.summary().errors.abs_rel, "aligned": aligned.summary().errors.abs_rel}


def depth_true_pose(
    data: Triplets,
    held: Triplets,
    weights: Path,
    version: str,
    vit_size,
    decoder_init: str,
    steps: int,
    lr: float,
    every: int,
    decoder_lr: Optional[float] = None,
) -> dict[str, Any]:
    """Train DepthNet + DV-LoRA (LoRA phase) with the exact motion and K; the curve of its held-out depth.

    ``decoder_lr``: another learning rate for the multi-scale decoders (PEFT's ``modules_to_save`` copies) than for
    the adapters (``lr``); the same when None.
    """
    torch.manual_seed(0)
    base = load_depth_anything(weights, version=version, vit_size=vit_size)
    if decoder_init == "depth-anything":
        warm_start_decoders(base, data.images[:: max(1, len(data) // 64), 0])
    model = apply_dvlora(base, dvlora.DVLoraConfig(r=4, warmup_steps=steps + 1))
    trained = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    decoders = [p for name, p in trained if ".modules_to_save." in name]
    others = [p for name, p in trained if ".modules_to_save." not in name]
    groups = [{"params": others}, {"params": decoders, "lr": decoder_lr if decoder_lr is not None else lr}]
    optimizer = torch.optim.AdamW(groups, lr=lr)
    generator = torch.Generator().manual_seed(0)
    curve, losses, start = [{"step": 0, **_depth_scores(model, held)}], [], time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(data), (4,), generator=generator)
        x = data.images[idx]
        disparities = model(x[:, 0], mode="multiscale").disparities
        depths = [
            disp_to_depth(F.interpolate(d, size=x.shape[-2:], mode="bilinear", align_corners=False), 0.1, 150.0)[1]
            for d in disparities
        ]
        # The true translation in network units: the scene's scale is free, so it is set by the predicted
        # scale-0 depth's median against the exact one (the motion the photometric loss would need).
        unit = depths[0].detach().flatten(1).median(1).values / data.depth[idx].flatten(1).median(1).values
        T = data.T[idx].clone()
        T[..., :3, 3] *= unit.view(-1, 1, 1)
        loss = 0.0
        for s, depth in enumerate(depths):
            reprojection = _min_reprojection(x, depth, data.K[idx], [T[:, 0], T[:, 1]]).mean()
            small = F.interpolate(x[:, 0], size=disparities[s].shape[-2:], mode="bilinear", antialias=True)
            smooth = edge_aware_smoothness(normalise_disparity(disparities[s]), small) / 2**s
            loss = loss + (reprojection + 1e-3 * smooth) / len(disparities)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
        if step % every == 0 or step == steps:
            curve.append({"step": step, "loss": float(np.mean(losses[-every:])), **_depth_scores(model, held)})
    result = {"decoder_init": decoder_init, "curve": curve, "seconds": time.perf_counter() - start}
    return result if decoder_lr is None else {**result, "decoder_lr": decoder_lr}


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tables", type=Path, required=True, help="A paper_tables.py output folder (its foundation).")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--decoder-lr", type=float, default=None, help="depth diagnostic: the decoders' own lr")
    parser.add_argument("--inits", nargs="+", default=["depth-anything", "random"], help="depth diagnostic starts")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--spacing", type=int, default=1)
    parser.add_argument(
        "--rotation",
        type=float,
        nargs="+",
        default=[ROTATED_DRAW_DEG],
        help="intrinsics diagnostic: besides the target's own draw, draws whose camera turns this many degrees per "
        "frame (the target's trajectory otherwise, with sinusoid periods of 30-90 frames)",
    )
    parser.add_argument(
        "--focal-scales",
        type=float,
        nargs="+",
        default=[0.6, 0.75, 0.9, 1.1, 1.33, 1.67],
        help="focal landscape: the focal-length scales k tried (1 is always added)",
    )
    parser.add_argument("--only", choices=("pose", "depth", "intrinsics", "focal", "basin"), default=None)
    parser.add_argument(
        "--pose-settings",
        nargs="+",
        default=["source_target:1e-3", "temporal:1e-2", "temporal:1e-3", "source_target:1e-2"],
        help="pose diagnostic: the nets trained, each ORDER:SCALE (input order, output scale)",
    )
    parser.add_argument(
        "--image-scales",
        type=int,
        default=1,
        help="pose diagnostic: the loss averaged over this many image scales (1: the training resolution's alone)",
    )
    parser.add_argument(
        "--after-warp",
        action="store_true",
        help="pose diagnostic with --image-scales: downsample the full-resolution warp, not the images before it",
    )
    parser.add_argument(
        "--spacings", type=int, nargs="+", default=[1, 3, 6], help="photometric basin: the frame spacings fitted"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    foundation = read_foundation(args.tables / "foundation")
    if foundation is None:
        parser.error(f"{args.tables}/foundation holds no finished foundation: run benchmarks/paper_tables.py first")
    f = foundation.config
    config = synthetic_domain(
        "target", num_frames=args.frames, width=f.width, height=f.height, seed=DRAW_SEED, scene_points="all"
    )
    root = ensure_synthetic_dataset(args.tables / "diagnostic_draw", config)
    if args.only == "basin":  # no network, no --spacing: one fit per spacing and loss
        result: dict[str, Any] = {"pose_basin": []}
        for spacing in args.spacings:
            data = load_triplets(root, config, spacing, f.height, f.width).split()[0]
            for pyramid in (False, True):
                r = {"spacing": spacing, **pose_basin(data, pyramid)}
                result["pose_basin"].append(r)
                print("pose_basin " + json.dumps(r), flush=True)
        return _write(result, args.json)
    data, held = load_triplets(root, config, args.spacing, f.height, f.width).split()
    result = {"spacing": args.spacing, "steps": args.steps, "lr": args.lr, "frames": len(data)}
    if args.only in (None, "pose"):
        result["pose_true_depth"] = []
        for order, scale in [(o, float(x)) for o, x in (setting.split(":") for setting in args.pose_settings)]:
            r = pose_true_depth(
                data, held, foundation.pose_weights, order, scale, args.steps, args.lr, args.every,
                image_scales=args.image_scales, after_warp=args.after_warp,
            )  # fmt: skip
            result["pose_true_depth"].append(r)
            print(f"pose_true_depth {order} x{scale:g}: " + json.dumps(r["curve"]), flush=True)
    if args.only in (None, "depth"):
        result["depth_true_pose"] = []
        for init in args.inits:
            r = depth_true_pose(
                data,
                held,
                foundation.weights,
                f.version,
                f.vit_size,
                init,
                args.steps,
                args.lr,
                args.every,
                decoder_lr=args.decoder_lr,
            )
            result["depth_true_pose"].append(r)
            print(f"depth_true_pose {init}: " + json.dumps(r["curve"]), flush=True)
    draws = [(None, data, held)]
    if args.only in (None, "intrinsics", "focal"):
        for degrees in args.rotation:
            rotated = replace(config, trajectory=dict(rotation_deg_per_frame=degrees, period_frames=ROTATED_PERIODS))
            root = ensure_synthetic_dataset(args.tables / f"diagnostic_draw_rotation{degrees:g}", rotated)
            draws.append((degrees, *load_triplets(root, rotated, args.spacing, f.height, f.width).split()))
    if args.only in (None, "focal"):
        result["focal_landscape"] = []
        for degrees, train_part, _ in draws:
            r = {
                "draw_rotation_deg_per_frame": degrees,
                "rotation_deg_per_frame": rotation_deg_per_frame(train_part, args.spacing),
                "landscape": focal_landscape(train_part, tuple(args.focal_scales)),
            }
            result["focal_landscape"].append(r)
            print(
                f"focal_landscape {r['rotation_deg_per_frame']:.2f} deg/frame: " + json.dumps(r["landscape"]),
                flush=True,
            )
    if args.only in (None, "intrinsics"):
        result["intrinsics_true_depth"] = []
        for degrees, train_part, held_part in draws:
            # the project's pose settings (temporal input order, output x 0.01)
            r = pose_true_depth(
                train_part, held_part, foundation.pose_weights, "temporal", 1e-2, args.steps, args.lr, args.every,
                learn_intrinsics=True,
            )  # fmt: skip
            r = {
                "draw_rotation_deg_per_frame": degrees,
                "rotation_deg_per_frame": rotation_deg_per_frame(train_part, args.spacing),
                **r,
            }
            result["intrinsics_true_depth"].append(r)
            print(
                f"intrinsics_true_depth {r['rotation_deg_per_frame']:.2f} deg/frame: " + json.dumps(r["curve"]),
                flush=True,
            )
    return _write(result, args.json)


def _write(result: dict[str, Any], path: Optional[Path]) -> int:
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
