"""The EndoDAC system: DepthNet + Pose-Intrinsics net (+ lighting modules) and the self-supervised objective.

One ``nn.Module`` holds every network so that accelerate / DDP wrap them together; its ``forward``
computes one stage of the reference's alternating scheme (BeileiCui/EndoDAC ``trainer_end_to_end.py``):

* ``stage="flow"``: the optical-flow ("position") network's loss L0 (registration vs the refined target,
  plus flow smoothness); the appearance-flow network runs without gradient;
* ``stage="main"``: the depth / pose / intrinsics / appearance-flow loss L; the optical flow runs
  without gradient.

Paper §2: ``I_{s→t} = π(z, K, R, t, I_s)`` and the photometric + edge-aware losses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import torch
from torch import Tensor, nn

from endodac_recipe.config import TrainConfig
from endodac_recipe.data import TrainBatch
from endodac_recipe.models import (
    AppearanceFlowNet,
    DepthNet,
    GroupedBatchNorm,
    OpticalFlowNet,
    PoseIntrinsicsNet,
    adapt_depth_net,
    apply_running_stats,
    build_base_depth_net,
    build_pose_net,
    compute_lighting_terms_batched,
    upsample_to,
)
from endodac_recipe.objective import (
    AppearanceFlowLoss,
    LightingTerms,
    LossWeights,
    MainLossBreakdown,
    MultiscaleLoss,
    PositionLossBreakdown,
    Reprojection,
    ReprojectionTerms,
    disp_to_depth,
    image_pyramid,
    invert_intrinsics,
    main_loss,
    main_loss_without_lighting,
    position_loss,
    warp_image,
)

Stage = Literal["flow", "main"]
NUM_SCALES = 4


@dataclass
class StageOutput:
    """What one stage computed: the loss to back-propagate, its terms, and detached images for logging.

    Attributes:
        loss: scalar.
        breakdown: the weighted terms (:class:`MainLossBreakdown` or :class:`PositionLossBreakdown`).
        disparity: (B, 1, H, W) scale-0 disparity in (0, 1) (main stage only).
        K: (B, 4, 4) pixel intrinsics used to warp (main stage only), for logging fx, fy, cx, cy.
        warped: (B, 3, H, W) scale-0 reconstruction of the target from each source frame (main stage).
        motion: scalar, the mean over pairs of |translation| / median scale-0 depth of the target (main
            stage): how far the predicted camera moves, relative to the scene, in one frame (a motionless
            pose gives 0, and then the warp does not depend on depth).
        refined_change: scalar, the mean over source frames f of mean|R_f - I_0| / mean|I_f - I_0| (main stage
            with the lighting modules): how far the appearance flow moved the target, relative to how much the
            source differs from it. Near 0 it corrects lighting; near 1 it turns the target into the source,
            and then a motionless camera explains the frames and the depth gets no signal.
    """

    loss: Tensor
    breakdown: MainLossBreakdown | PositionLossBreakdown
    disparity: Optional[Tensor] = None
    K: Optional[Tensor] = None
    warped: list[Tensor] = field(default_factory=list)
    motion: Optional[Tensor] = None
    refined_change: Optional[Tensor] = None


class EndoDACSystem(nn.Module):
    """All networks of a run. ``forward(batch, stage)`` returns a :class:`StageOutput`.

    Args:
        depth: the (adapted) DepthNet; called as ``depth(images, mode="multiscale")``.
        pose: the Pose-Intrinsics net.
        position, transform: the optical-flow and appearance-flow networks, or None (lighting off).
        learn_intrinsics: warp with the predicted K (else the batch's K at scale 0).
        weights: loss weights; min_depth / max_depth: the disparity parameterisation.
        channels_last: feed the convolutional networks channels-last images and make their weights
            channels-last (``pose``, ``position`` and ``transform`` are converted in place).
            :func:`build_system` chooses it by device and input size
            (:func:`channels_last_pays`): against the step before batching, 1.20x with it and 1.17x without
            at the quickstart config, 0.96x at the paper's 256x320 where channels-last weight gradients are
            slower (2 CPU threads, ``benchmarks/README.md``; gaps of ~3 % are inside the run-to-run
            spread). oneDNN blocks its channels-last convolutions differently, so some
            gradients move by up to ~1 % (norm-relative) from the NCHW path's; that is float32 rounding of
            an ill-conditioned objective, not another computation: against a float64 run of the same step,
            the NCHW float32 path is itself up to ~14 % off on the optical-flow heads (their loss is ~1e-7
            at the start, so their gradients are mostly cancellation), and channels-last is no further off.

    The pose and lighting networks run once over all source frames, stacked along the batch, with BatchNorm
    normalising each frame's chunk separately and updating its running statistics in the per-frame order
    (:class:`~endodac_recipe.models.batching.GroupedBatchNorm`): the losses, gradients and statistics of one
    call per source frame, to float rounding (``tests/test_fast_step.py`` compares them with a per-frame
    reference that lives in the tests).
    """

    def __init__(
        self,
        depth: nn.Module,
        pose: PoseIntrinsicsNet,
        position: Optional[OpticalFlowNet],
        transform: Optional[AppearanceFlowNet],
        *,
        learn_intrinsics: bool = True,
        weights: LossWeights = LossWeights(),
        min_depth: float = 0.1,
        max_depth: float = 150.0,
        channels_last: bool = True,
        appearance_flow_loss: AppearanceFlowLoss = "full",
        true_motion: bool = False,
        reprojection: Reprojection = "mean",
        auto_mask: bool = False,
        multiscale_loss: MultiscaleLoss = "upsampled",
    ) -> None:
        super().__init__()
        if (position is None) != (transform is None):
            raise ValueError("the lighting modules come as a pair: give both position and transform, or neither")
        self.depth = depth
        self.pose = pose
        self.position = position
        self.transform = transform
        #: False holds the appearance flow at zero (R = I_0; the transform network gets no gradient): the
        #: trainer sets it from ``--appearance-flow-start``.
        self.appearance_flow_on = True
        #: False holds the DepthNet: its forward runs without gradients (a pose warm-up, ``--depth-start``).
        self.depth_on = True
        #: What the appearance flow learns from (:data:`~endodac_recipe.objective.losses.AppearanceFlowLoss`).
        self.appearance_flow_loss: AppearanceFlowLoss = appearance_flow_loss
        self.learn_intrinsics = learn_intrinsics
        #: Warp with the batch's true motion (``--motion ground-truth``, the oracle) instead of the pose net's.
        self.true_motion = true_motion
        if true_motion and learn_intrinsics:
            raise ValueError("the true motion warps with the data's K (learn_intrinsics=False)")
        self.weights = weights
        #: How the sources' photometric errors combine and whether auto-masking runs (lighting off only;
        #: :func:`~endodac_recipe.objective.losses.main_loss_without_lighting`).
        self.reprojection, self.auto_mask = reprojection, auto_mask
        #: Where each scale's photometric error is taken (:data:`~endodac_recipe.objective.losses.MultiscaleLoss`).
        self.multiscale_loss: MultiscaleLoss = multiscale_loss
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.channels_last = channels_last
        if self.channels_last:
            # The convolution weights channels-last too: else every call of a channels-last convolution
            # first copies its weight into that layout (measured: the 512-channel 3x3 weights' copies alone
            # were ~50 ms of a 3.8 s step, 2 CPU threads).
            for net in (pose, position, transform):
                if net is not None:
                    net.to(memory_format=torch.channels_last)

    @property
    def lighting(self) -> bool:
        return self.position is not None

    def set_stage_modes(self, stage: Stage) -> None:
        """Train mode for the stage's trained networks, eval mode (BatchNorm statistics) for the rest."""
        self.train()
        if self.lighting:
            frozen = [self.depth, self.pose, self.transform] if stage == "flow" else [self.position]
            for module in frozen:
                module.eval()

    def forward(self, batch: TrainBatch, stage: Stage = "main") -> StageOutput:
        if stage == "flow":
            return self._flow_stage(batch)
        if stage != "main":
            raise ValueError(f"stage must be 'flow' or 'main', got {stage!r}")
        return self._main_stage(batch)

    def _sources(self, batch: TrainBatch) -> list[int]:
        return [f for f in batch.frame_ids if f != 0]

    def _lighting_terms(self, batch: TrainBatch, stage: Stage) -> list[LightingTerms]:
        """The lighting terms of every source frame, each lighting network called once over all of them."""
        assert self.position is not None and self.transform is not None
        active = self.transform if self.appearance_flow_on else None  # None: the appearance flow held at zero
        sources = self._sources(batch)
        return compute_lighting_terms_batched(
            self.position,
            active,
            batch.frame(0),
            [batch.frame(f) for f in sources],
            batch.frame(0, augmented=True),
            [batch.frame(f, augmented=True) for f in sources],
            train_position=stage == "flow",
            channels_last=self.channels_last,
        )

    def _flow_stage(self, batch: TrainBatch) -> StageOutput:
        if not self.lighting:
            raise ValueError("the flow stage needs the lighting modules (lighting is off)")
        lighting = self._lighting_terms(batch, "flow")
        breakdown = position_loss(image_pyramid(batch.frame(0), NUM_SCALES), lighting, self.weights)
        return StageOutput(loss=breakdown.total, breakdown=breakdown)

    def _main_stage(self, batch: TrainBatch) -> StageOutput:
        target, target_aug = batch.frame(0), batch.frame(0, augmented=True)
        h, w = target.shape[-2:]
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.depth_on):
            disparities = self.depth(target_aug, mode="multiscale").disparities
        # each scale's depth at the frame's resolution (EndoDAC, monodepth2) or at its own (monodepth v1)
        at = disparities if self.multiscale_loss == "downsampled" else [upsample_to(d, h, w) for d in disparities]
        depths = [disp_to_depth(d, self.min_depth, self.max_depth)[1] for d in at]
        warped, used_K, T = self._reproject_batched(batch, target_aug, depths)
        reprojection = ReprojectionTerms(
            target_pyramid=image_pyramid(target, NUM_SCALES),
            disparities=tuple(disparities),
            reprojected=tuple(warped),
            sources=tuple(batch.frame(f) for f in self._sources(batch)) if self.auto_mask else (),
        )
        refined_change = None
        if self.lighting:
            lighting = self._lighting_terms(batch, "main")
            breakdown = main_loss(reprojection, lighting, self.weights, appearance_flow_loss=self.appearance_flow_loss)
            refined_change = _refined_change(lighting, target, [batch.frame(f) for f in self._sources(batch)])
        else:
            breakdown = main_loss_without_lighting(
                reprojection, self.weights, combine=self.reprojection, auto_mask=self.auto_mask
            )
        return StageOutput(
            loss=breakdown.total,
            breakdown=breakdown,
            disparity=disparities[0].detach(),
            K=used_K.detach() if used_K is not None else None,
            warped=[w_[0].detach() for w_ in warped],
            motion=_motion(T, depths[0]),
            refined_change=refined_change,
        )

    def _reproject_batched(
        self, batch: TrainBatch, target_aug: Tensor, depths: list[Tensor]
    ) -> tuple[list[tuple[Tensor, ...]], Optional[Tensor], Tensor]:
        """Every source frame warped into the target with each scale's depth: one pose-net call and one warp per
        scale over all source frames (stacked along the batch, source-major).

        Each pair warps with its own predicted K (the reference reuses the (+1, 0) pair's K for both).

        Returns:
            Per source frame the warped source at each scale ((B, 3, H, W) each), the last pair's K (B, 4, 4),
            and T (n B, 4, 4) of every pair.
        """
        sources = self._sources(batch)
        n, b = len(sources), target_aug.shape[0]
        source = torch.cat([batch.frame(f) for f in sources])
        if self.true_motion:
            T = _true_transforms(batch, depths[0])
            K, inv_K = batch.K[:, 0].repeat(n, 1, 1), batch.inv_K[:, 0].repeat(n, 1, 1)
            per_scale = self._warps(source, depths, K, inv_K, T, n)
            return [tuple(image[i * b : (i + 1) * b] for image in per_scale) for i in range(n)], K[(n - 1) * b :], T
        src_aug = torch.cat([batch.frame(f, augmented=True) for f in sources])
        tgt_aug = torch.cat([target_aug] * n)
        if self.channels_last:
            src_aug = src_aug.contiguous(memory_format=torch.channels_last)
            tgt_aug = tgt_aug.contiguous(memory_format=torch.channels_last)
        after = torch.tensor([f > 0 for f in sources], device=src_aug.device).repeat_interleave(b)
        with GroupedBatchNorm(self.pose, n) as stats:
            out = self.pose(src_aug, tgt_aug, source_after_target=after)
        apply_running_stats([stats.chunk_stats(i) for i in range(n)])
        if self.learn_intrinsics:
            K, inv_K = out.K, out.inv_K
        else:
            K, inv_K = batch.K[:, 0].repeat(n, 1, 1), batch.inv_K[:, 0].repeat(n, 1, 1)
        per_scale = self._warps(source, depths, K, inv_K, out.T, n)
        warped = [tuple(image[i * b : (i + 1) * b] for image in per_scale) for i in range(n)]
        return warped, K[(n - 1) * b :], out.T

    def _warps(self, source: Tensor, depths: list[Tensor], K: Tensor, inv_K: Tensor, T: Tensor, n: int) -> list[Tensor]:
        """The stacked sources (n B, 3, H, W) warped with each scale's depth (B, 1, ., .): at the frame's resolution,
        or (``--multiscale-loss downsampled``) each source downsampled to the scale (the image pyramid's filter) and
        warped with K's first two rows divided by 2^s (monodepth2's scaled K)."""
        if self.multiscale_loss == "upsampled":
            return [warp_image(source, depth.repeat(n, 1, 1, 1), K, inv_K, T).image for depth in depths]
        warped = []
        for s, (image, depth) in enumerate(zip(image_pyramid(source, len(depths)), depths)):
            if s == 0:
                K_s, inv_K_s = K, inv_K
            else:
                K_s = K.clone()
                K_s[:, :2] /= 2**s
                inv_K_s = invert_intrinsics(K_s)
            warped.append(warp_image(image, depth.repeat(n, 1, 1, 1), K_s, inv_K_s, T).image)
        return warped


def _true_transforms(batch: TrainBatch, depth: Tensor) -> Tensor:
    """(n B, 4, 4) the batch's true T(target -> source), source-major, translation in the network's depth units.

    Self-supervision leaves the scene's scale free, so each sample's translation (mm) is scaled by the median of the
    predicted scale-0 ``depth`` (B, 1, H, W) over the median of the exact one: the motion at the scale the network
    predicts, as the photometric loss would need it.
    """
    if batch.motion is None or batch.depth_median is None:
        raise ValueError("the batch carries no true motion: build the training data with true_motion=True")
    unit = depth.detach().flatten(1).median(dim=1).values / batch.depth_median
    T = batch.motion.transpose(0, 1).clone()  # (n, B, 4, 4)
    T[..., :3, 3] *= unit.view(1, -1, 1)
    return T.reshape(-1, 4, 4)


def _refined_change(lighting: list[LightingTerms], target: Tensor, sources: list[Tensor]) -> Tensor:
    """Mean over sources f of mean|R_f^0 - I_0| / mean|I_f - I_0|: how far the appearance flow moved the target."""
    with torch.no_grad():
        ratios = [
            (terms.refined[0] - target).abs().mean() / (source - target).abs().mean().clamp_min(1e-8)
            for terms, source in zip(lighting, sources, strict=True)
        ]
        return torch.stack(ratios).mean()


def _motion(T: Tensor, depth: Tensor) -> Tensor:
    """Mean |t| / median depth over the (n B) pairs (``T`` for n sources of a B batch, ``depth`` (B, 1, H, W))."""
    with torch.no_grad():
        scene = depth.detach().flatten(1).median(dim=1).values
        n = T.shape[0] // scene.shape[0]
        return (T[:, :3, 3].detach().norm(dim=1) / scene.repeat(n)).mean()


# ------------------------------------------------------------------------------------ construction
#: On a CPU, the largest input (height x width) at which the convolutional networks run channels-last. Measured with
#: ``benchmarks/train_step.py`` on 2 cores (``benchmarks/README.md``): at 128x160 (20,480 px) channels-last is the
#: faster layout (its forward passes gain more than its weight gradients lose); at 256x320 (81,920 px) oneDNN's
#: channels-last weight gradients are 15-17 % slower and the whole step is slower than NCHW. The bound lies between.
CPU_CHANNELS_LAST_MAX_PIXELS = 2 * 128 * 160


def channels_last_pays(device: torch.device, height: int, width: int) -> bool:
    """Whether the pose and lighting networks should run channels-last on ``device`` at ``height`` x ``width``.

    On CUDA always (cuDNN's channels-last kernels are its fast path for these convolutions); on a CPU up to
    :data:`CPU_CHANNELS_LAST_MAX_PIXELS`; elsewhere (MPS, XLA, ...) not, the layout every backend supports.
    """
    if device.type == "cuda":
        return True
    return device.type == "cpu" and height * width <= CPU_CHANNELS_LAST_MAX_PIXELS


def build_system(
    config: TrainConfig,
    base: Optional[DepthNet] = None,
    *,
    channels_last: Optional[bool] = None,
    device: Optional[torch.device] = None,
) -> EndoDACSystem:
    """Every network of a run, with the run's seed (random encoders unless ``config.pose_weights``).

    ``channels_last``: see :class:`EndoDACSystem`; None chooses the layout that is faster for the run's input size
    on ``device``, where the networks will train (:func:`channels_last_pays`; default: the CPU). The networks are
    built on the CPU either way.
    """
    if channels_last is None:
        device = device if device is not None else torch.device("cpu")
        channels_last = channels_last_pays(device, config.data.height, config.data.width)
    base = base if base is not None else build_base_depth_net(config.model, config.optimisation.seed)
    with torch.random.fork_rng():
        torch.manual_seed(config.optimisation.seed + 2)
        depth = adapt_depth_net(base, config.model, config.optimisation.warmup_steps)
    encoder_weights = config.model.pose_weights or None
    with torch.random.fork_rng():
        torch.manual_seed(config.optimisation.seed + 1)
        pose = build_pose_net(config.model, encoder_weights)
        position = OpticalFlowNet(encoder_weights=encoder_weights) if config.model.lighting else None
        transform = (
            AppearanceFlowNet(encoder_weights=encoder_weights, head_init=config.model.appearance_flow_init)
            if config.model.lighting
            else None
        )
    return EndoDACSystem(
        depth,
        pose,
        position,
        transform,
        learn_intrinsics=config.model.intrinsics == "learn",
        weights=LossWeights(
            disparity_smoothness=config.model.disparity_smoothness, ssim_alpha=config.model.ssim_weight
        ),
        min_depth=config.model.min_depth,
        max_depth=config.model.max_depth,
        channels_last=channels_last,
        appearance_flow_loss=config.model.appearance_flow_loss,
        true_motion=config.model.motion == "ground-truth",
        reprojection=config.model.reprojection,
        auto_mask=config.model.auto_mask,
        multiscale_loss=config.model.multiscale_loss,
    )
