"""The EndoDAC trainer (paper §2-3; BeileiCui/EndoDAC ``trainer_end_to_end.py``): two AdamW, DV-LoRA phases.

Per batch (:meth:`Trainer.train_step`), with the lighting modules on:
  1. ``flow`` stage: only the optical-flow network is in train mode; L0 steps the flow optimiser;
  2. ``main`` stage: DepthNet adapters + decoders, Pose-Intrinsics net and appearance-flow network;
     L steps the main optimiser; then the DV-LoRA :class:`dvlora.PhaseScheduler` counts the step.
Both learning rates decay stepwise per epoch. accelerate places the networks, runs mixed precision and
multi-process data parallel (``accelerate launch --num_processes N -m endodac_recipe.train``; the
global batch is split across processes, so N processes see the same batches as one).

The run's state (step, epoch, position in the epoch, optimisers, schedulers, phase schedule) lives on the
:class:`Trainer`; :meth:`Trainer.restore` puts a checkpoint back, :meth:`Trainer.checkpoint` writes one
(:mod:`endodac_recipe.training.checkpoint`), :meth:`Trainer.log` writes TensorBoard. Data order and
augmentation are functions of (seed, epoch, index), so a resumed run continues the same sequence of batches.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.utils import DataLoaderConfiguration, DistributedDataParallelKwargs
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

import dvlora
from endodac_recipe.atomic_files import remove_stale_temporaries, save_checkpoint, save_safetensors, write_text_atomic
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, TrainConfig, starts_of
from endodac_recipe.data import TrainBatch, collate_train, resolve_data_path, training_samples
from endodac_recipe.models import DepthNet, build_base_depth_net, synchronise_batch_norms, warm_start_decoders
from endodac_recipe.run_folder import (
    CHECKPOINT_FORMAT,
    RunDescription,
    RunFolder,
    TrainedRun,
    average_intrinsics,
    measure_intrinsics_verdict,
    read_training_checkpoint,
)
from endodac_recipe.training.checkpoint import (
    check_resumed_config,
    ever_trainable,
    load_trainable_state,
    rng_state,
    set_rng_state,
    trainable_state,
)
from endodac_recipe.training.data import EpochSampler, build_training_data
from endodac_recipe.training.memory import StepShape, check_step_fits
from endodac_recipe.training.optimisers import build_optimizers, load_optimizer_state
from endodac_recipe.training.system import EndoDACSystem, StageOutput, build_system

#: Training frames the decoder warm start measures the head's output on.
CALIBRATION_FRAMES = 64


class TrainingDivergedError(RuntimeError):
    """A loss became NaN or infinite; the message names the step and the last good checkpoint."""


@dataclass
class TrainResult:
    """What :func:`train` did: the run folder, steps taken, final phase, losses (first / last), and the networks
    it trained with their description (``trained``: what evaluation and the export take)."""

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
    trained: TrainedRun
    #: Per step of this invocation: the photometric (reprojection) loss, and |t| / median depth of the
    #: predicted motion (:attr:`~endodac_recipe.training.system.StageOutput.motion`).
    curves: dict[str, list[float]] = field(default_factory=dict)


def calibration_frames(dataset: torch.utils.data.Dataset, count: int = CALIBRATION_FRAMES) -> torch.Tensor:
    """(N, 3, H, W) target frames of ``count`` training samples spread evenly over the data set (no labels).

    Read under a forked RNG, so that the run's random stream is the same with and without them.
    """
    n = len(dataset)
    picks = sorted({round(i * (n - 1) / max(1, count - 1)) for i in range(min(count, n))})
    with torch.random.fork_rng():
        return torch.stack([dataset[i].color[0] for i in picks])


def prepare_run(
    config: TrainConfig, folder: RunFolder, accelerator: Accelerator, dataset: Optional[torch.utils.data.Dataset] = None
) -> tuple[DepthNet, Optional[dict]]:
    """Check the run folder, then create it and save the config and the base weights.

    Every refusal (a finished run without --resume, a missing checkpoint, a resume with other options)
    comes before anything is written, so a refused start leaves the run folder as it was. Returns the
    frozen DepthNet and, on --resume, the checkpoint's content. A new run with ``--decoder-init
    depth-anything`` warm-starts the decoders from the head on ``dataset``'s frames
    (:func:`~endodac_recipe.models.warm_start_decoders`; on resume the checkpoint holds them).
    """
    if folder.checkpoint.exists() and not config.run.resume:
        raise FileExistsError(
            f"{folder.root} already holds a training run; pass --resume to continue it or choose another --output-dir."
        )
    if config.run.resume and not folder.checkpoint.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {folder.checkpoint}.")
    state = None
    if config.run.resume:
        state = read_training_checkpoint(folder.checkpoint)
        check_resumed_config(state["config"], config, folder.checkpoint)
    # On resume the frozen base is read back, not rebuilt from the seed (another torch could draw differently).
    options, seed = config.model, config.optimisation.seed
    base = folder.load_base_depth_net(options, seed) if config.run.resume else build_base_depth_net(options, seed)
    calibration, drawn = None, None
    if not config.model.weights and not config.run.resume and config.model.decoder_init == "depth-anything":
        # The random base as drawn, before the warm start: runs of one seed then share one frozen DepthNet whatever
        # frames calibrated their decoders (docs/guides/several-endoscopes.md), as runs from one weights file do;
        # the warm-started decoders are the adapter's trained copies (PEFT's modules_to_save), in the checkpoint.
        drawn = {k: v.detach().clone() for k, v in base.state_dict().items()}
    if config.model.decoder_init == "depth-anything" and not config.run.resume:
        if dataset is None:
            raise ValueError("--decoder-init depth-anything needs the training frames to calibrate the decoders.")
        calibration = warm_start_decoders(base, calibration_frames(dataset))
    if accelerator.is_main_process:
        folder.root.mkdir(parents=True, exist_ok=True)
        # A process killed while writing leaves its temporary file behind; no writer of this run is alive now.
        for path in (folder.checkpoint, folder.base_weights):
            remove_stale_temporaries(path)
        config.save_yaml(folder.config)
        if not config.model.weights and not folder.base_weights.exists():
            # A random base cannot be rebuilt from a file name: keep it, so export / evaluate find it.
            save_safetensors(folder.base_weights, drawn or base.state_dict(), metadata={"format": "endodac-depthnet"})
        if calibration is not None:
            write_text_atomic(folder.decoder_calibration, json.dumps(calibration.to_dict(), indent=2) + "\n")
    return base, state


class Trainer:
    """One training run (or its resumption): set up, then :meth:`fit`.

    Args:
        config: the resolved configuration; ``config.output_dir`` is the run folder.
        quiet: no progress bar.
    """

    def __init__(self, config: TrainConfig, *, quiet: bool = False) -> None:
        self.started = time.perf_counter()
        self.config, self.folder = config, RunFolder(Path(config.run.output_dir))
        self.accelerator = Accelerator(
            mixed_precision=config.optimisation.mixed_precision,
            # accelerate 1.x ignores Accelerator(split_batches=...): only the data loader configuration splits.
            dataloader_config=DataLoaderConfiguration(split_batches=True),
            kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        )
        # Before any data or network is allocated:
        check_step_fits(StepShape.of(config.data, config.model, config.optimisation), self.accelerator.device)
        # The main process generates the synthetic default first; the others then find it.
        data_path = resolve_data_path(config.data) if self.accelerator.is_main_process else None
        self.accelerator.wait_for_everyone()
        self.data_path = data_path or resolve_data_path(config.data)
        self.dataset = build_training_data(
            config.data,
            config.model,
            self.data_path,
            seed=config.optimisation.seed,
            batch_size=config.optimisation.batch_size,
        )
        base, saved = prepare_run(config, self.folder, self.accelerator, self.dataset)
        self.system = build_system(config, base, device=self.accelerator.device)
        if self.accelerator.num_processes > 1:  # N processes with one global batch normalise like one process
            synchronise_batch_norms(self.system)
        self.trainable = set(ever_trainable(self.system))
        self.main_opt, self.flow_opt = build_optimizers(self.system, config.optimisation, self.accelerator.device)
        self.loader = DataLoader(
            self.dataset,
            batch_size=config.optimisation.batch_size,
            sampler=EpochSampler(len(self.dataset), config.optimisation.seed),
            collate_fn=collate_train,
            num_workers=config.data.num_workers,
            drop_last=True,
        )
        self.steps_per_epoch = len(self.loader)
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"no full batch of {config.optimisation.batch_size} in {len(self.dataset)} samples; lower --batch-size."
            )
        self.total_steps = config.optimisation.max_steps or self.steps_per_epoch * config.optimisation.epochs
        decay = dict(step_size=config.optimisation.lr_step_epochs, gamma=config.optimisation.lr_gamma)
        self.main_sched = torch.optim.lr_scheduler.StepLR(self.main_opt, **decay)
        self.flow_sched = torch.optim.lr_scheduler.StepLR(self.flow_opt, **decay) if self.flow_opt is not None else None
        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        if saved is not None:
            self.restore(saved)
        self._distribute(saved)
        self.losses: list[float] = []
        self.photometric: list[float] = []
        self.motion: list[float] = []
        self.refined_change: list[float] = []
        self.writer = None
        if self.accelerator.is_main_process:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.folder.tensorboard))
        self.progress = tqdm(
            total=self.total_steps,
            initial=self.step,
            desc="train",
            unit="step",
            disable=quiet or not self.accelerator.is_local_main_process,
        )
        self._last_log = (time.perf_counter(), self.step)

    # ------------------------------------------------------------------------------ named steps
    def restore(self, saved: dict[str, Any]) -> None:
        """Put a checkpoint back: trained tensors, optimisers, schedulers, step / epoch / batch, RNG.

        Called before the networks are distributed; the phase schedule and the loss scaler follow in
        :meth:`_distribute`, which needs the prepared optimiser.
        """
        load_trainable_state(self.system, saved["trained"], self.trainable)
        load_optimizer_state(self.main_opt, saved["optimizers"]["main"])
        self.main_sched.load_state_dict(saved["schedulers"]["main"])
        if self.flow_opt is not None:
            load_optimizer_state(self.flow_opt, saved["optimizers"]["flow"])
            self.flow_sched.load_state_dict(saved["schedulers"]["flow"])
        self.step, self.epoch, self.batch_in_epoch = saved["step"], saved["epoch"], saved["batch_in_epoch"]
        set_rng_state(saved["rng"])

    def _distribute(self, saved: Optional[dict[str, Any]]) -> None:
        """accelerate's placement and data parallel, then the DV-LoRA phase schedule over the prepared optimiser.

        The schedule is built after ``prepare`` so that data parallel sees every adapter tensor trainable.
        """
        accelerator = self.accelerator
        # ``distributed``: the system as accelerate wraps it (data parallel); ``system``: the networks themselves.
        self.distributed, self.main_opt, self.loader = accelerator.prepare(self.system, self.main_opt, self.loader)
        if self.flow_opt is not None:
            self.flow_opt = accelerator.prepare(self.flow_opt)
        self.system = accelerator.unwrap_model(self.distributed)
        self.phases = None
        if self.config.model.adapter == "dvlora":
            self.phases = dvlora.PhaseScheduler(
                self.system.depth, warmup_steps=self.config.optimisation.warmup_steps, optimizer=self.main_opt.optimizer
            )
            if saved is not None:
                self.phases.load_state_dict(saved["phases"])
        if saved is not None and saved.get("scaler") is not None and accelerator.scaler is not None:
            accelerator.scaler.load_state_dict(saved["scaler"])

    def train_step(self, batch: TrainBatch) -> tuple[StageOutput, float]:
        """One optimiser step of each stage on ``batch``; returns the main stage's output and loss."""
        if self.system.lighting:
            self.system.set_stage_modes("flow")
            flow_out = self.distributed(batch, "flow")
            self._finite(flow_out, "optical-flow")
            self.flow_opt.zero_grad(set_to_none=True)
            self.accelerator.backward(flow_out.loss)
            self.flow_opt.step()
        self.system.appearance_flow_on = self.step >= self.config.optimisation.appearance_flow_start
        self.system.depth_on = depth_on = self.step >= self.config.optimisation.depth_start
        self.system.set_stage_modes("main")
        out = self.distributed(batch, "main")
        loss = self._finite(out, "main")
        self.main_opt.zero_grad(set_to_none=True)
        self.accelerator.backward(out.loss)
        self.main_opt.step()  # a held DepthNet has no gradients: AdamW leaves its tensors as they are
        if self.phases is not None and depth_on:  # DV-LoRA's schedule counts the steps the DepthNet trains
            self.phases.step()
        self.step += 1
        self.batch_in_epoch += 1
        self.losses.append(loss)
        self.photometric.append(float(out.breakdown.reprojection.detach()))
        self.motion.append(float(out.motion) if out.motion is not None else float("nan"))
        self.refined_change.append(float(out.refined_change) if out.refined_change is not None else float("nan"))
        self.progress.update(1)
        return out, loss

    def end_epoch(self) -> None:
        """Count the epoch and decay both learning rates."""
        self.epoch += 1
        self.batch_in_epoch = 0
        self.main_sched.step()
        if self.flow_sched is not None:
            self.flow_sched.step()

    def checkpoint(self) -> None:
        """Write ``checkpoints/last.pt`` atomically (main process; every process waits for it)."""
        self.accelerator.wait_for_everyone()
        if not self.accelerator.is_main_process:
            return
        scaler = self.accelerator.scaler
        save_checkpoint(
            self.folder.checkpoint,
            {
                "format": CHECKPOINT_FORMAT,
                "step": self.step,
                "epoch": self.epoch,
                "batch_in_epoch": self.batch_in_epoch,
                "trained": trainable_state(self.system, self.trainable),
                "optimizers": {
                    "main": self.main_opt.optimizer.state_dict(),
                    "flow": self.flow_opt.optimizer.state_dict() if self.flow_opt else None,
                },
                "schedulers": {
                    "main": self.main_sched.state_dict(),
                    "flow": self.flow_sched.state_dict() if self.flow_sched else None,
                },
                "phases": self.phases.state_dict() if self.phases else None,
                "rng": rng_state(),
                "scaler": scaler.state_dict() if scaler is not None else None,
                "config": self.config.to_dict(),
            },
        )

    def log(self, out: StageOutput, loss: float, batch: TrainBatch) -> None:
        """Every ``--log-every`` steps: loss and samples/s on the progress bar, scalars to TensorBoard.

        Images (input, disparity, warped neighbours) go to TensorBoard every fourth time.
        """
        every = max(1, self.config.run.log_every)
        if self.step % every != 0 and self.step != self.total_steps:
            return
        now = time.perf_counter()
        last_time, last_step = self._last_log
        rate = (self.step - last_step) * self.config.optimisation.batch_size / max(now - last_time, 1e-9)
        self._last_log = (now, self.step)
        self.progress.set_postfix(loss=f"{loss:.4f}", samples_s=f"{rate:.1f}")
        if self.writer is not None:
            _write_tensorboard(
                self.writer, self.step, out, self.main_opt, self.phases, batch, self.step % (4 * every) == 0
            )

    # ------------------------------------------------------------------------------------ loop
    def fit(self, stop_after: Optional[int] = None) -> TrainResult:
        """Train to the last step (or stop, after a checkpoint, once ``stop_after`` steps are done in total)."""
        interrupted = False
        while self.step < self.total_steps and not interrupted:
            for batch in self._epoch_batches():
                out, loss = self.train_step(batch)
                self.log(out, loss, batch)
                epoch_done = self.batch_in_epoch >= self.steps_per_epoch
                if epoch_done:
                    self.end_epoch()
                if epoch_done or self.step % max(1, self.config.run.checkpoint_every) == 0:
                    self.checkpoint()
                if self.step >= self.total_steps:
                    break
                if stop_after is not None and self.step >= stop_after:
                    interrupted = True
                    break
        self.checkpoint()
        return self.finish()

    def _epoch_batches(self):
        """The batches of the current epoch, from where an interrupted epoch stopped."""
        # The prepared loader passes its own epoch counter to the sampler and the data set when iterated
        # (and skip_first_batches copies it), so set it there: data order and augmentation follow the epoch.
        self.loader.set_epoch(self.epoch)
        # accelerate's set_epoch reaches the data set only when the sampler has no set_epoch of its own, which
        # is never the case once the sampler is sharded over processes: set the augmentation's epoch directly.
        self.dataset.set_epoch(self.epoch)
        if self.batch_in_epoch:
            return self.accelerator.skip_first_batches(self.loader, self.batch_in_epoch)
        return self.loader

    def describe(self) -> RunDescription:
        """The trained model's description, with the intrinsics it warps with measured now (main process; the
        others leave them None): the Pose-Intrinsics net's K averaged over the run's training frames, or the data's.
        """
        config = self.config
        intrinsics, verdict = None, None
        if self.accelerator.is_main_process:
            frames = training_samples(
                config.data,
                self.data_path,
                augment=False,
                seed=config.optimisation.seed,
                true_motion=config.model.motion == "ground-truth",
            )
            intrinsics = average_intrinsics(self.system.pose, frames, learn=config.model.intrinsics == "learn")
            if config.model.intrinsics == "learn" and config.run.intrinsics_verdict:
                verdict = measure_intrinsics_verdict(
                    self.system.depth, self.system.pose, frames,
                    min_depth=config.model.min_depth, max_depth=config.model.max_depth,
                )  # fmt: skip
        return RunDescription.of_options(
            config.data, config.model, step=self.step, intrinsics=intrinsics, intrinsics_verdict=verdict
        )

    def finish(self) -> TrainResult:
        """Close the logs, describe the trained model, write ``run_description.json`` and ``training_summary.json``
        (main process) and return the result."""
        self.progress.close()
        if self.writer is not None:
            self.writer.close()
        description = self.describe()
        trained = TrainedRun(
            self.folder, self.system.depth, self.system.pose, description, self.step, self.config.to_dict()
        )
        losses, photometric = self.losses, self.photometric
        result = TrainResult(
            run_dir=self.folder.root,
            steps=self.step,
            epochs_done=self.epoch,
            phase=self.phases.phase if self.phases else None,
            first_loss=losses[0] if losses else float("nan"),
            last_loss=losses[-1] if losses else float("nan"),
            photometric_start=float(np.mean(photometric[:5])) if photometric else float("nan"),
            photometric_end=float(np.mean(photometric[-5:])) if photometric else float("nan"),
            seconds=time.perf_counter() - self.started,
            system=self.system,
            trained=trained,
            curves={
                "photometric": list(photometric),
                "motion": list(self.motion),
                "refined_change": list(self.refined_change),
            },
        )
        if self.accelerator.is_main_process:
            description.save(self.folder.description)
            summary = {
                k: (str(v) if isinstance(v, Path) else v)
                for k, v in vars(result).items()
                if k not in ("system", "trained")
            }
            summary["depth_net_init"] = self.config.model.weights or "random"
            summary["starts"] = starts_of(self.config)
            if description.intrinsics_verdict is not None:
                summary["intrinsics_verdict"] = description.intrinsics_verdict.text
            if not self.config.model.weights:
                summary["note"] = RANDOM_WEIGHTS_NOTE
            write_text_atomic(self.folder.summary, json.dumps(summary, indent=2))
        return result

    def _finite(self, output: StageOutput, stage: str) -> float:
        """The loss as a float; a NaN or infinite loss on any process stops every process."""
        value = float(output.loss.detach())
        finite = math.isfinite(value)
        accelerator = self.accelerator
        if accelerator.num_processes > 1:
            # Every process must stop together, or the others would wait for it in the gradient all-reduce.
            flag = torch.tensor([1.0 if finite else 0.0], device=accelerator.device)
            finite = bool(accelerator.reduce(flag, reduction="sum").item() == accelerator.num_processes)
        if not finite:
            last = self.folder.checkpoint if self.folder.checkpoint.is_file() else None
            where = (
                f"the last good checkpoint is {last} (resume with --resume)"
                if last
                else "no checkpoint was written yet"
            )
            raise TrainingDivergedError(
                f"the {stage} loss is {value} at step {self.step} (on this or another process); training stopped, "
                f"{where}. Lower --lr, or check the data."
            )
        return value


def train(config: TrainConfig, *, stop_after: Optional[int] = None, quiet: bool = False) -> TrainResult:
    """Train (or resume) a run; returns a :class:`TrainResult`.

    Args:
        stop_after: stop (after writing a checkpoint) once this many steps are done in total, as if
            interrupted; used to test exact resumption.
        quiet: no progress bar.
    """
    return Trainer(config, quiet=quiet).fit(stop_after)


def _write_tensorboard(writer, step: int, out: StageOutput, optimizer, phases, batch: TrainBatch, images: bool) -> None:
    for name, value in out.breakdown.scalars("loss/").items():
        writer.add_scalar(name, value, step)
    writer.add_scalar("lr/main", optimizer.param_groups[0]["lr"], step)
    if phases is not None:
        writer.add_scalar("dvlora/phase_vector", float(phases.phase == "vector"), step)
    if out.motion is not None:
        writer.add_scalar("motion/translation_over_depth", float(out.motion), step)
    if out.refined_change is not None:
        writer.add_scalar("lighting/refined_change", float(out.refined_change), step)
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
