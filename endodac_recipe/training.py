"""The EndoDAC training loop (paper §2-3; BeileiCui/EndoDAC ``trainer_end_to_end.py``).

Two AdamW optimisers, DV-LoRA phases, checkpoints.

Per batch, with the lighting modules on:
  1. ``flow`` stage: only the optical-flow network is in train mode; L0 steps the flow optimiser;
  2. ``main`` stage: DepthNet adapters + decoders, Pose-Intrinsics net and appearance-flow network;
     L steps the main optimiser; then the DV-LoRA :class:`dvlora.PhaseScheduler` counts the step.
Both learning rates decay stepwise per epoch. accelerate places the networks, runs mixed precision and
multi-process data parallel (``accelerate launch --num_processes N -m endodac_recipe.train``; the
global batch is split across processes, so N processes see the same batches as one).

Exact resume: the checkpoint holds the trained tensors, both optimisers and schedulers, the phase
schedule, the step / epoch / batch position and the RNG state; data order and augmentation are
functions of (seed, epoch, index), so a resumed run continues the same sequence of batches.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.utils import DataLoaderConfiguration, DistributedDataParallelKwargs
from torch import nn
from torch.utils.data import DataLoader, Sampler
from tqdm.auto import tqdm

import dvlora
from endodac_recipe.atomic_files import load_checkpoint, remove_stale_temporaries, save_checkpoint, save_safetensors
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, TrainConfig
from endodac_recipe.data import build_train_dataset, collate_train, ensure_synthetic_dataset
from endodac_recipe.data.samples import TrainBatch
from endodac_recipe.models import DepthNet
from endodac_recipe.system import EndoDACSystem, StageOutput, build_base_depth_net, build_system

CHECKPOINT_FORMAT = "endodac-train-checkpoint/1"


class TrainingDivergedError(RuntimeError):
    """A loss became NaN or infinite; the message names the step and the last good checkpoint."""


@dataclass
class RunFiles:
    """Where a run writes: ``config.yaml``, ``checkpoints/last.pt``, ``base/depth_net.safetensors``,
    ``tensorboard/``, ``metrics.json`` / ``metrics.md`` (evaluation), ``export/``."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoint(self) -> Path:
        return self.root / "checkpoints" / "last.pt"

    @property
    def base_weights(self) -> Path:
        return self.root / "base" / "depth_net.safetensors"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    @property
    def export(self) -> Path:
        return self.root / "export"

    @property
    def summary(self) -> Path:
        return self.root / "training_summary.json"


@dataclass
class TrainResult:
    """What :func:`train` did: the run folder, steps taken, final phase, losses (first / last)."""

    run_dir: Path
    steps: int
    epochs_done: int
    phase: Optional[str]
    first_loss: float
    last_loss: float
    photometric_start: float
    photometric_end: float
    seconds: float
    system: EndoDACSystem


class EpochSampler(Sampler[int]):
    """A shuffled order that is a function of (seed, epoch) only, so an interrupted epoch can be replayed."""

    def __init__(self, size: int, seed: int) -> None:
        self.size, self.seed, self.epoch = size, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return iter(torch.randperm(self.size, generator=generator).tolist())

    def __len__(self) -> int:
        return self.size


# --------------------------------------------------------------------------------------- data
def resolve_data_path(config: TrainConfig) -> Path:
    """The training data root; the synthetic default is generated on first use."""
    if config.data == "synthetic":
        from endodac_recipe.data.synthetic import MARKER, SyntheticConfig

        root = Path(config.data_path) if config.data_path else None
        if root is not None and not config.synthetic_frames and (root / MARKER).is_file():
            return root  # a complete synthetic data set, whatever its generator config
        synthetic = SyntheticConfig(num_frames=config.synthetic_frames) if config.synthetic_frames else None
        # Without --data-path every generator config has its own cache folder (synthetic_cache_root).
        return ensure_synthetic_dataset(root, synthetic)
    if not config.data_path:
        raise ValueError(f"--data {config.data} needs --data-path (the data root, video file or frame folder).")
    path = Path(config.data_path)
    if not path.exists():
        raise FileNotFoundError(f"--data-path {path} does not exist.")
    return path


def build_training_data(config: TrainConfig, data_path: Path, augment: bool = True):
    intrinsics = None
    if config.camera_intrinsics is not None:
        fx, fy, cx, cy = config.camera_intrinsics
        intrinsics = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)
    dataset = build_train_dataset(
        config.data,
        data_path,
        height=config.height,
        width=config.width,
        frame_ids=tuple(config.frame_ids),
        split=config.split,
        augment=augment,
        intrinsics=intrinsics,
        skip_bad=config.skip_bad,
        seed=config.seed,
    )
    if config.intrinsics == "given" and not dataset.intrinsics_known:
        raise ValueError(
            f"--intrinsics given, but the {config.data} data at {data_path} has no known intrinsics: pass "
            "--camera-intrinsics FX FY CX CY (normalised), or --intrinsics learn."
        )
    if len(dataset) < config.batch_size:
        raise ValueError(f"the training data has {len(dataset)} samples, fewer than --batch-size {config.batch_size}.")
    return dataset


# -------------------------------------------------------------------------------- optimisers
def _ever_trainable(system: EndoDACSystem) -> dict[str, nn.Parameter]:
    """Every parameter that trains in some phase or stage (all adapter tensors, not the frozen base)."""
    return {n: p for n, p in system.named_parameters() if p.requires_grad}


def build_optimizers(system: EndoDACSystem, config: TrainConfig):
    """The paper's two AdamW optimisers: flow network; everything else that trains.

    Built over every adapter tensor before the DV-LoRA phase is set (the rule in ``dvlora.phase``), so
    u and v train after the warm-up.
    """
    flow_params = [p for p in system.position.parameters() if p.requires_grad] if system.lighting else []
    flow_ids = {id(p) for p in flow_params}
    main_params = [p for p in system.parameters() if p.requires_grad and id(p) not in flow_ids]
    main = torch.optim.AdamW(main_params, lr=config.lr, weight_decay=config.weight_decay)
    flow = torch.optim.AdamW(flow_params, lr=config.flow_lr, weight_decay=config.weight_decay) if flow_params else None
    return main, flow


# ---------------------------------------------------------------------------------- the loop
def _trainable_state(system: EndoDACSystem, names: set[str]) -> dict[str, torch.Tensor]:
    state = system.state_dict()
    # Buffers (BatchNorm statistics) of the pose / lighting networks change during training too.
    keep = names | {n for n, _ in system.named_buffers() if not n.startswith("depth.")}
    return {k: v for k, v in state.items() if k in keep}


def _load_trainable_state(system: EndoDACSystem, state: dict[str, torch.Tensor], names: set[str]) -> None:
    expected = set(_trainable_state(system, names))
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(
            f"checkpoint does not match this run's networks: {len(missing)} missing (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}); was it written with other options?"
        )
    own = system.state_dict()
    for key, value in state.items():
        if own[key].shape != value.shape:
            raise ValueError(
                f"checkpoint tensor {key} has shape {tuple(value.shape)}, the run has {tuple(own[key].shape)}."
            )
        own[key].copy_(value)


def _rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


#: Options a resumed run may change: where it stops, how it logs and what it does afterwards.
RESUMABLE_CHANGES = frozenset(
    {
        "output_dir",
        "resume",
        "max_steps",
        "epochs",
        "num_workers",
        "checkpoint_every",
        "log_every",
        "evaluate",
        "export",
        "eval_data",
        "eval_data_path",
        "skip_bad",
        "data_path",
    }
)


def _check_resumed_config(saved: dict[str, Any], config: TrainConfig, path: Path) -> None:
    """Refuse to resume with options that change what is trained (the result would not be a continuation)."""
    current = config.to_dict()
    changed = sorted(k for k in current if k not in RESUMABLE_CHANGES and saved.get(k) != current[k])
    if changed:
        details = ", ".join(f"{k}: {saved.get(k)!r} -> {current[k]!r}" for k in changed[:6])
        raise ValueError(
            f"--resume: {path} was written with other options ({details}). Resume with the run's own options "
            f"(they are in config.yaml), or start a new run with another --output-dir."
        )


def _finite_or_raise(
    output: StageOutput, stage: str, step: int, files: RunFiles, accelerator: Optional[Accelerator] = None
) -> float:
    value = float(output.loss.detach())
    finite = math.isfinite(value)
    if accelerator is not None and accelerator.num_processes > 1:
        # Every process must stop together, or the others would wait for it in the gradient all-reduce.
        flag = torch.tensor([1.0 if finite else 0.0], device=accelerator.device)
        finite = bool(accelerator.reduce(flag, reduction="sum").item() == accelerator.num_processes)
    if not finite:
        last = files.checkpoint if files.checkpoint.is_file() else None
        where = (
            f"the last good checkpoint is {last} (resume with --resume)" if last else "no checkpoint was written yet"
        )
        raise TrainingDivergedError(
            f"the {stage} loss is {value} at step {step} (on this or another process); training stopped, {where}. "
            "Lower --lr, or check the data."
        )
    return value


def prepare_run(config: TrainConfig, files: RunFiles, accelerator: Accelerator) -> tuple[DepthNet, Optional[dict]]:
    """Check the run folder, then create it and save the config and the base weights.

    Every refusal (a finished run without --resume, a missing checkpoint, a resume with other options)
    comes before anything is written, so a refused start leaves the run folder as it was. Returns the
    frozen DepthNet and, on --resume, the checkpoint's content.
    """
    if files.checkpoint.exists() and not config.resume:
        raise FileExistsError(
            f"{files.root} already holds a training run; pass --resume to continue it or choose another --output-dir."
        )
    if config.resume and not files.checkpoint.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {files.checkpoint}.")
    state = None
    if config.resume:
        state = load_checkpoint(files.checkpoint)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{files.checkpoint} is not an EndoDAC training checkpoint.")
        _check_resumed_config(state["config"], config, files.checkpoint)
    # On resume the frozen base is read back, not rebuilt from the seed (another torch could draw differently).
    base = load_base_depth_net(config, files) if config.resume else build_base_depth_net(config)
    if accelerator.is_main_process:
        files.root.mkdir(parents=True, exist_ok=True)
        # A process killed while writing leaves its temporary file behind; no writer of this run is alive now.
        for path in (files.checkpoint, files.base_weights):
            remove_stale_temporaries(path)
        config.save_yaml(files.config)
        if not config.weights and not files.base_weights.exists():
            # A random base cannot be rebuilt from a file name: keep it, so export / evaluate find it.
            save_safetensors(files.base_weights, base.state_dict(), metadata={"format": "endodac-depthnet"})
    return base, state


def train(config: TrainConfig, *, stop_after: Optional[int] = None, quiet: bool = False) -> TrainResult:
    """Train (or resume) a run; returns a :class:`TrainResult`.

    Args:
        stop_after: stop (after writing a checkpoint) once this many steps are done in total, as if
            interrupted; used to test exact resumption.
        quiet: no progress bar.
    """
    start_time = time.perf_counter()
    files = RunFiles(Path(config.output_dir))
    accelerator = Accelerator(
        mixed_precision=config.mixed_precision,
        # accelerate 1.x ignores Accelerator(split_batches=...): only the data loader configuration splits.
        dataloader_config=DataLoaderConfiguration(split_batches=True),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
    )
    data_path = resolve_data_path(config) if accelerator.is_main_process else None
    accelerator.wait_for_everyone()
    data_path = data_path or resolve_data_path(config)
    dataset = build_training_data(config, data_path)
    base, state = prepare_run(config, files, accelerator)
    system = build_system(config, base)
    trainable = _ever_trainable(system)
    main_opt, flow_opt = build_optimizers(system, config)
    sampler = EpochSampler(len(dataset), config.seed)
    loader = DataLoader(
        dataset,
        batch_size=config.batch_size,
        sampler=sampler,
        collate_fn=collate_train,
        num_workers=config.num_workers,
        drop_last=True,
    )
    steps_per_epoch = len(loader)
    if steps_per_epoch == 0:
        raise ValueError(f"no full batch of {config.batch_size} in {len(dataset)} samples; lower --batch-size.")
    total_steps = config.max_steps or steps_per_epoch * config.epochs
    main_sched = torch.optim.lr_scheduler.StepLR(main_opt, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
    flow_sched = (
        torch.optim.lr_scheduler.StepLR(flow_opt, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
        if flow_opt is not None
        else None
    )

    step, epoch, batch_in_epoch = 0, 0, 0
    if state is not None:
        _load_trainable_state(system, state["trained"], set(trainable))
        main_opt.load_state_dict(state["optimizers"]["main"])
        main_sched.load_state_dict(state["schedulers"]["main"])
        if flow_opt is not None:
            flow_opt.load_state_dict(state["optimizers"]["flow"])
            flow_sched.load_state_dict(state["schedulers"]["flow"])
        step, epoch, batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]
        _set_rng_state(state["rng"])

    system, main_opt, loader = accelerator.prepare(system, main_opt, loader)
    if flow_opt is not None:
        flow_opt = accelerator.prepare(flow_opt)
    inner: EndoDACSystem = accelerator.unwrap_model(system)
    phases = None
    if config.adapter == "dvlora":
        phases = dvlora.PhaseScheduler(inner.depth, warmup_steps=config.warmup_steps, optimizer=main_opt.optimizer)
        if config.resume:
            phases.load_state_dict(state["phases"])
    if config.resume and state.get("scaler") is not None and accelerator.scaler is not None:
        accelerator.scaler.load_state_dict(state["scaler"])

    writer = None
    if accelerator.is_main_process:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(files.tensorboard))

    def write_checkpoint(path: Path) -> None:
        accelerator.wait_for_everyone()
        if not accelerator.is_main_process:
            return
        save_checkpoint(
            path,
            {
                "format": CHECKPOINT_FORMAT,
                "step": step,
                "epoch": epoch,
                "batch_in_epoch": batch_in_epoch,
                "trained": _trainable_state(inner, set(trainable)),
                "optimizers": {
                    "main": main_opt.optimizer.state_dict(),
                    "flow": flow_opt.optimizer.state_dict() if flow_opt else None,
                },
                "schedulers": {
                    "main": main_sched.state_dict(),
                    "flow": flow_sched.state_dict() if flow_sched else None,
                },
                "phases": phases.state_dict() if phases else None,
                "rng": _rng_state(),
                "scaler": accelerator.scaler.state_dict() if accelerator.scaler is not None else None,
                "config": config.to_dict(),
            },
        )

    losses: list[float] = []
    photometric: list[float] = []
    progress = tqdm(
        total=total_steps,
        initial=step,
        desc="train",
        unit="step",
        disable=quiet or not accelerator.is_local_main_process,
    )
    last_time, last_step = time.perf_counter(), step

    def end_epoch() -> None:
        nonlocal epoch, batch_in_epoch
        epoch += 1
        batch_in_epoch = 0
        main_sched.step()
        if flow_sched is not None:
            flow_sched.step()

    interrupted = False
    while step < total_steps and not interrupted:
        # The prepared loader passes its own epoch counter to the sampler and the data set when iterated
        # (and skip_first_batches copies it), so set it there: data order and augmentation follow the epoch.
        loader.set_epoch(epoch)
        # accelerate's set_epoch reaches the data set only when the sampler has no set_epoch of its own, which
        # is never the case once the sampler is sharded over processes: set the augmentation's epoch directly.
        dataset.set_epoch(epoch)
        epoch_loader = accelerator.skip_first_batches(loader, batch_in_epoch) if batch_in_epoch else loader
        for batch in epoch_loader:
            batch: TrainBatch
            if inner.lighting:
                inner.set_stage_modes("flow")
                flow_out = system(batch, "flow")
                _finite_or_raise(flow_out, "optical-flow", step, files, accelerator)
                flow_opt.zero_grad(set_to_none=True)
                accelerator.backward(flow_out.loss)
                flow_opt.step()
            inner.set_stage_modes("main")
            out = system(batch, "main")
            loss = _finite_or_raise(out, "main", step, files, accelerator)
            main_opt.zero_grad(set_to_none=True)
            accelerator.backward(out.loss)
            main_opt.step()
            if phases is not None:
                phases.step()
            step += 1
            batch_in_epoch += 1
            losses.append(loss)
            photometric.append(float(out.breakdown.reprojection.detach()))
            progress.update(1)
            if step % max(1, config.log_every) == 0 or step == total_steps:
                now = time.perf_counter()
                rate = (step - last_step) * config.batch_size / max(now - last_time, 1e-9)
                last_time, last_step = now, step
                progress.set_postfix(loss=f"{loss:.4f}", samples_s=f"{rate:.1f}")
                if writer is not None:
                    _log(
                        writer,
                        step,
                        out,
                        inner,
                        main_opt,
                        phases,
                        batch,
                        images=step % (4 * max(1, config.log_every)) == 0,
                    )
            epoch_done = batch_in_epoch >= steps_per_epoch
            if epoch_done:
                end_epoch()
            if epoch_done or step % max(1, config.checkpoint_every) == 0:
                write_checkpoint(files.checkpoint)
            if step >= total_steps:
                break
            if stop_after is not None and step >= stop_after:
                interrupted = True
                break
    write_checkpoint(files.checkpoint)
    progress.close()
    if writer is not None:
        writer.close()
    result = TrainResult(
        run_dir=files.root,
        steps=step,
        epochs_done=epoch,
        phase=phases.phase if phases else None,
        first_loss=losses[0] if losses else float("nan"),
        last_loss=losses[-1] if losses else float("nan"),
        photometric_start=float(np.mean(photometric[:5])) if photometric else float("nan"),
        photometric_end=float(np.mean(photometric[-5:])) if photometric else float("nan"),
        seconds=time.perf_counter() - start_time,
        system=inner,
    )
    if accelerator.is_main_process:
        summary = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(result).items() if k != "system"}
        summary["depth_net_init"] = config.weights or "random"
        if not config.weights:
            summary["note"] = RANDOM_WEIGHTS_NOTE
        files.summary.write_text(json.dumps(summary, indent=2))
    return result


def _log(
    writer, step: int, out: StageOutput, system: EndoDACSystem, optimizer, phases, batch: TrainBatch, images: bool
) -> None:
    for name, value in out.breakdown.scalars("loss/").items():
        writer.add_scalar(name, value, step)
    writer.add_scalar("lr/main", optimizer.param_groups[0]["lr"], step)
    if phases is not None:
        writer.add_scalar("dvlora/phase_vector", float(phases.phase == "vector"), step)
    if out.K is not None:
        h, w = batch.color.shape[-2:]
        K = out.K.float().mean(0)
        for name, value in (("fx", K[0, 0] / w), ("fy", K[1, 1] / h), ("cx", K[0, 2] / w), ("cy", K[1, 2] / h)):
            writer.add_scalar(f"intrinsics/{name}", float(value), step)
    if images and out.disparity is not None:
        disp = out.disparity[0]
        writer.add_image("input/target", batch.frame(0)[0].clamp(0, 1), step)
        writer.add_image("disparity/scale0", (disp / disp.max().clamp_min(1e-6)).clamp(0, 1), step)
        for f, warped in zip([f for f in batch.frame_ids if f != 0], out.warped):
            writer.add_image(f"warped/from_{f:+d}", warped[0].clamp(0, 1), step)


def load_trained_system(
    run_dir: Path | str, checkpoint: Optional[Path] = None
) -> tuple[EndoDACSystem, TrainConfig, dict]:
    """Rebuild a run's networks from ``config.yaml``, its base weights and its last checkpoint (CPU, eval mode)."""
    files = RunFiles(Path(run_dir))
    if not files.config.is_file():
        raise FileNotFoundError(f"{files.root} is not a training run: {files.config} is missing.")
    config = TrainConfig.from_yaml(files.config)
    config.resume = False
    state = load_checkpoint(checkpoint or files.checkpoint)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{checkpoint or files.checkpoint} is not an EndoDAC training checkpoint.")
    base = load_base_depth_net(config, files)
    system = build_system(config, base)
    _load_trainable_state(system, state["trained"], set(_ever_trainable(system)))
    if state.get("phases"):
        dvlora.PhaseScheduler(system.depth, warmup_steps=config.warmup_steps).load_state_dict(state["phases"])
    return system.eval(), config, state


def load_base_depth_net(config: TrainConfig, files: RunFiles) -> DepthNet:
    """The run's frozen DepthNet: the saved random base if there is one, else ``config.weights``."""
    if files.base_weights.is_file():
        from safetensors.torch import load_file

        config_no_weights = TrainConfig.from_dict({**config.to_dict(), "weights": ""})
        net = build_base_depth_net(config_no_weights)
        net.load_state_dict(load_file(files.base_weights), strict=True)
        return net
    if not config.weights:
        raise FileNotFoundError(f"{files.base_weights} is missing and the run names no --weights file.")
    return build_base_depth_net(config)
