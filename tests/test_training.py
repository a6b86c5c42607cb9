"""The EndoDAC training loop: what each phase trains, resumption, phases across runs, learning, errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file

from endodac_recipe.atomic_files import load_checkpoint, save_checkpoint
from endodac_recipe.cli.train import build_parser as train_parser
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, TrainConfig, resolve_arguments
from endodac_recipe.data.errors import DataError
from endodac_recipe.pipeline import UNRECORDED_PRESET
from endodac_recipe.run_folder import RunFolder as RunFiles
from endodac_recipe.training.optimisers import fused_adamw_runs_on
from endodac_recipe.training.system import build_system
from endodac_recipe.training.trainer import Trainer, TrainingDivergedError, train
from recipe_fixtures import (
    TINY_SYNTHETIC,
    CommandResult,
    constant_floor_by_hand,
    file_size_limit,
    load_trained_system,
    no_traceback_one_line,
    run_command,
    tiny_config,
    tiny_synthetic,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_synthetic(tmp_path_factory.mktemp("synthetic") / "data")


def _initial_state(config: TrainConfig) -> dict[str, torch.Tensor]:
    """The networks as a run of ``config`` starts (warm-started decoders included), from a run folder beside it."""
    root = Path(config.run.output_dir)
    trainer = Trainer(
        config.with_options(resume=False, output_dir=str(root.with_name(root.name + "-start"))), quiet=True
    )
    state = {k: v.detach().clone() for k, v in trainer.system.state_dict().items()}
    trainer.finish()
    return state


def _group(name: str) -> str:
    for marker, group in (
        (".dvlora_A.", "A"),
        (".dvlora_B.", "B"),
        (".dvlora_u.", "u"),
        (".dvlora_v.", "v"),
        (".dvlora_neck.", "neck"),
        (".modules_to_save.", "decoders"),
        ("original_module", "frozen"),
    ):
        if marker in name:
            return group
    for prefix in ("pose.", "position.", "transform."):
        if name.startswith(prefix):
            return prefix[:-1]
    return "frozen"


def _changed_groups(before: dict[str, torch.Tensor], system) -> dict[str, set[bool]]:
    groups: dict[str, set[bool]] = {}
    for name, value in system.state_dict().items():
        if not value.is_floating_point() or "num_batches_tracked" in name:
            continue
        if "running_" in name:  # BatchNorm statistics move in train mode
            continue
        groups.setdefault(_group(name), set()).add(not torch.equal(value, before[name]))
    return groups


@pytest.mark.parametrize("phase, warmup", [("lora", 5), ("vector", 0)])
def test_one_step_changes_exactly_what_the_phase_trains(data: Path, tmp_path: Path, phase: str, warmup: int) -> None:
    config = tiny_config(data, tmp_path / "run", max_steps=1, warmup_steps=warmup)
    before = _initial_state(config)
    result = train(config, quiet=True)
    assert result.phase == phase and result.steps == 1
    system, _, _ = load_trained_system(tmp_path / "run")
    changed = _changed_groups(before, system)
    trains = {"lora": {"A", "B"}, "vector": {"u", "v"}}[phase] | {"neck", "decoders", "pose", "position", "transform"}
    frozen = {"A", "B", "u", "v"} - trains | {"frozen"}
    for group in trains:
        # B starts at 0, so A gets no gradient at the first step: A is checked in the resume test instead.
        if group == "A":
            continue
        # The ConvNeck blocks and (the measured starts) the appearance-flow heads start at zero, so at the first step
        # only their last layers get a gradient.
        partly = group == "neck" or (group == "transform" and config.model.appearance_flow_init == "zero")
        assert changed[group] == {True} or (partly and True in changed[group]), f"{phase}: {group} did not train"
    for group in frozen:
        assert changed[group] == {False}, f"{phase}: {group} changed but is frozen"


def test_the_appearance_flow_starts_at_its_step_and_a_resume_keeps_the_schedule(data: Path, tmp_path: Path) -> None:
    # the heads at PyTorch's default init, the paper's: zero heads (the measured starts) leave R = I_0 at the first step
    # the flow is on too, and the test reads the start from R moving
    steps = dict(max_steps=3, warmup_steps=5, appearance_flow_start=2, appearance_flow_init="default")
    config = tiny_config(data, tmp_path / "run", **steps)
    before = _initial_state(config)
    held = train(config, stop_after=2, quiet=True)
    system, _, _ = load_trained_system(tmp_path / "run")
    changed = _changed_groups(before, system)
    assert changed["transform"] == {False}, "the appearance-flow network trained before its start"
    assert True in changed["position"] and True in changed["pose"]
    assert held.curves["refined_change"] == [0.0, 0.0]  # R = I_0 exactly while it is held
    resumed = train(tiny_config(data, tmp_path / "run", resume=True, **steps), quiet=True)
    assert resumed.steps == 3 and resumed.curves["refined_change"][0] > 0
    system, _, _ = load_trained_system(tmp_path / "run")
    assert True in _changed_groups(before, system)["transform"]


def _trained(run: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(RunFiles(run).checkpoint)["trained"]


@pytest.mark.slow  # over 20 s on 2 cores (the default suite's budget is 10 min)
def test_interrupt_and_resume_equals_uninterrupted(data: Path, tmp_path: Path) -> None:
    # 28 training samples, batch 4: 7 steps per epoch, so the cut (step 8) and the resumption are in epoch 1
    steps = dict(max_steps=9, warmup_steps=3, checkpoint_every=2, batch_size=4, lighting=False)
    full = train(tiny_config(data, tmp_path / "full", **steps), quiet=True)
    partial = train(tiny_config(data, tmp_path / "cut", **steps), stop_after=8, quiet=True)
    assert partial.steps == 8 and partial.epochs_done == 1
    resumed = train(tiny_config(data, tmp_path / "cut", resume=True, **steps), quiet=True)
    assert resumed.steps == full.steps == 9 and resumed.phase == full.phase == "vector"
    a, b = _trained(tmp_path / "full"), _trained(tmp_path / "cut")
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"{len(different)} tensors differ after resuming, e.g. {different[:3]}"
    initial = _initial_state(tiny_config(data, tmp_path / "x", **steps))
    assert any(".dvlora_A." in k and not torch.equal(a[k], initial[k]) for k in a)
    state = load_checkpoint(RunFiles(tmp_path / "cut").checkpoint)
    assert state["step"] == 9 and state["phases"]["num_steps"] == 9 and state["epoch"] == 1
    with pytest.raises(ValueError, match=r"other options \(lr"):
        train(tiny_config(data, tmp_path / "cut", resume=True, lr=1.0, **{**steps, "max_steps": 10}), quiet=True)


def test_refuses_to_overwrite_a_run_and_resume_needs_a_checkpoint(data: Path, tmp_path: Path) -> None:
    train(tiny_config(data, tmp_path / "run", max_steps=1), quiet=True)
    with pytest.raises(FileExistsError, match="--resume"):
        train(tiny_config(data, tmp_path / "run", max_steps=1), quiet=True)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(tiny_config(data, tmp_path / "empty", max_steps=1, resume=True), quiet=True)


def _cli(*args: str, cwd: Path) -> CommandResult:
    return run_command("train", *args, cwd=cwd)


def _common_flags(data: Path) -> list[str]:
    return [
        "--data",
        "synthetic",
        "--data-path",
        str(data),
        "--height",
        "64",
        "--width",
        "96",
        "--batch-size",
        "2",
        "--num-workers",
        "0",
        "--evaluate",
        "off",
        "--seed",
        "7",
    ]


def test_a_checkpoint_that_does_not_fit_ends_training_with_one_line_and_no_file(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    flags = [*_common_flags(data), "--max-steps", "1", "--lighting", "off", "--output-dir", str(run)]
    with file_size_limit(1 << 20):  # 1 MiB: config.yaml fits, the ~100 MB checkpoint does not
        result = _cli(*flags, cwd=tmp_path)
    assert result.returncode == 1
    line = no_traceback_one_line(result.stderr)
    # the first file over the limit is the random base's weights, base/depth_net.safetensors
    assert line.startswith(f"error: could not write {run / 'base' / 'depth_net.safetensors'}: "), line
    assert "File too large" in line and "Free disk space" in line
    assert not RunFiles(run).checkpoint.exists()
    assert not (run / "base" / "depth_net.safetensors").exists() and not list(run.rglob(".*.tmp"))


@pytest.mark.slow  # over 20 s on 2 cores (the default suite's budget is 10 min)
def test_same_seed_exports_same_A_B_and_different_u_v(data: Path, tmp_path: Path) -> None:
    # the long run takes flags; the short one the long run's saved config.yaml, edited, with a flag on top
    long = _cli(
        *_common_flags(data),
        "--max-steps",
        "8",
        "--warmup-steps",
        "3",
        "--output-dir",
        str(tmp_path / "long"),
        cwd=tmp_path,
    )
    assert long.returncode == 0, long.stderr[-3000:]
    options = yaml.safe_load((tmp_path / "long" / "config.yaml").read_text())
    options.update(max_steps=3, batch_size=99, output_dir=str(tmp_path / "short"))
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(options))
    short = _cli("--config", str(tmp_path / "run.yaml"), "--batch-size", "2", cwd=tmp_path)
    assert short.returncode == 0, short.stderr[-3000:]
    for name, result in (("short", short), ("long", long)):
        assert "where everything went" in result.stdout
        assert list((tmp_path / name / "tensorboard").glob("events.out.tfevents.*"))
    short = load_file(tmp_path / "short" / "export" / "adapters" / "default" / "adapter_model.safetensors")
    long = load_file(tmp_path / "long" / "export" / "adapters" / "default" / "adapter_model.safetensors")
    assert short.keys() == long.keys()
    factors = [k for k in short if k.endswith(("dvlora_A", "dvlora_B"))]
    vectors = [k for k in short if k.endswith(("dvlora_u", "dvlora_v"))]
    assert factors and vectors
    assert all(torch.equal(short[k], long[k]) for k in factors), "A and B must stop changing after the warm-up"
    assert all(not torch.equal(short[k], long[k]) for k in vectors), "u and v must train after the warm-up"
    saved = TrainConfig.from_yaml(tmp_path / "long" / "config.yaml")
    assert saved.optimisation.max_steps == 8 and saved.optimisation.warmup_steps == 3 and saved.optimisation.seed == 7
    short_config = TrainConfig.from_yaml(tmp_path / "short" / "config.yaml")
    assert (
        short_config.optimisation.max_steps == 3
        and short_config.optimisation.batch_size == 2
        and short_config.data.height == 64
    )


@pytest.fixture(scope="module")
def rotating_data(tmp_path_factory) -> Path:
    """The tiny set with a camera that turns about both image axes within each sequence.

    Focal lengths are observable from video only through rotation (Gordon et al., "Depth from Videos in the
    Wild", ICCV 2019, §3): a translating camera's flow scales with f / Z, which the unknown depth scale
    absorbs. The default trajectories turn slowly (periods of 120-360 frames), so a 16-frame sequence may
    barely pitch and fy would not be learnable there.
    """
    from endodac_recipe.data import ensure_synthetic_dataset
    from endodac_recipe.data.synthetic import SyntheticConfig, TrajectoryConfig

    trajectory = TrajectoryConfig(rotation_deg_per_frame=1.5, period_frames=(12.0, 24.0))
    config = SyntheticConfig(**TINY_SYNTHETIC, trajectory=trajectory)
    return ensure_synthetic_dataset(tmp_path_factory.mktemp("rotating") / "data", config)


@pytest.mark.slow  # about 2.5 minutes on 2 CPU cores
def test_learns_on_synthetic_sequence(rotating_data: Path, tmp_path: Path) -> None:
    from endodac_recipe.data import training_samples
    from endodac_recipe.run_folder import average_intrinsics

    def run_intrinsics(pose, config):  # what the run's description records (Trainer.describe)
        frames = training_samples(config.data, data, augment=False, seed=config.optimisation.seed)
        return average_intrinsics(pose, frames, learn=True)

    data = rotating_data
    config = tiny_config(data, tmp_path / "run", max_steps=100, warmup_steps=60, lr=3e-3, lighting=False, batch_size=4)
    before = build_system(config)
    with torch.no_grad():
        k0 = run_intrinsics(before.pose, config)
    result = train(config, quiet=True)
    # photometric loss (mean of the last 5 steps against the first 5) falls by more than 15 %
    assert result.photometric_end < 0.85 * result.photometric_start, (result.photometric_start, result.photometric_end)
    # The run's learned fx / W, fy / H (the mean over its training pairs, as the export reports them) move
    # from the initial guess (ln 2 + 0.5) toward the true (0.82, 1.02): their summed error falls by more
    # than a third. Not each one alone: after 100 steps one focal length can still drift the wrong way
    # with the float rounding of another thread count (at 1 thread: fx 0.37 -> 0.07, fy 0.17 -> 0.26;
    # at 2 threads both fell).
    with torch.no_grad():
        k1 = run_intrinsics(result.system.pose, config)
    true = np.array([0.82, 1.02])
    err0, err1 = np.abs(np.array(k0[:2]) - true), np.abs(np.array(k1[:2]) - true)
    assert err1.sum() < (2 / 3) * err0.sum(), (err0, err1)


def test_nan_loss_stops_with_step_and_checkpoint(data: Path, tmp_path: Path) -> None:
    config = tiny_config(data, tmp_path / "run", max_steps=3, lr=1e30, flow_lr=1e30, checkpoint_every=1)
    with pytest.raises(TrainingDivergedError, match=r"at step \d+.*(last good checkpoint|no checkpoint)"):
        train(config, quiet=True)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--height", "70"], "multiple of 32"),
        (["--vit-height", "50"], "multiple of the ViT patch size 14"),
        (["--frame-ids", "1", "0"], "must start with 0"),
    ],
)
def test_bad_options_fail_before_training(data: Path, tmp_path: Path, flags: list[str], message: str) -> None:
    result = _cli(*_common_flags(data), *flags, "--output-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode != 0 and message in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_data_path_without_usable_frames(tmp_path: Path) -> None:
    empty = tmp_path / "frames"
    empty.mkdir()
    config = tiny_config(empty, tmp_path / "run", data="folder")
    with pytest.raises(DataError, match=str(empty).replace("/", ".")):
        train(config, quiet=True)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_adapter_config_that_matches_nothing(data: Path, tmp_path: Path) -> None:
    from endodac_recipe.models import adapt_depth_net, build_base_depth_net

    config = tiny_config(data, tmp_path / "run")
    config.model.rank = 0  # past the config's own check, to reach dvlora's
    seed = config.optimisation.seed
    with pytest.raises(ValueError, match="r must be a positive integer"):
        adapt_depth_net(build_base_depth_net(config.model, seed), config.model, config.optimisation.warmup_steps)
    import dvlora
    from endodac_recipe.models import apply_dvlora

    with pytest.raises(ValueError, match="matched no module"):
        apply_dvlora(build_base_depth_net(config.model, seed), dvlora.DVLoraConfig(target_modules=["nope"]))


def _two_processes(*command: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    """Two CPU processes of ``command`` (a script or ``-m module``) through torchrun, as accelerate's CPU
    data parallel needs: ``accelerate launch --cpu`` starts one process whatever --num_processes says."""
    environment = dict(os.environ, PYTHONUNBUFFERED="1", ACCELERATE_USE_CPU="true", OMP_NUM_THREADS="1", **env)
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *command],
        cwd=cwd,
        env=environment,
        capture_output=True,
        text=True,
        timeout=1200,
        check=False,
    )


def _relative_differences(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, float]:
    """Per network, the relative difference of all its trained tensors together, ||a - b|| / ||a||."""
    assert a.keys() == b.keys()
    sums: dict[str, list[float]] = {}
    for key, value in a.items():
        if value.is_floating_point():
            group = sums.setdefault(key.split(".")[0], [0.0, 0.0])
            group[0] += (value.double() - b[key].double()).square().sum().item()
            group[1] += value.double().square().sum().item()
    return {name: (d / n) ** 0.5 for name, (d, n) in sums.items()}


@pytest.mark.slow  # two processes through torchrun and two single-process runs: 3-4 minutes on 2 cores
def test_two_process_accelerate_run_agrees_with_one_process(data: Path, tmp_path: Path) -> None:
    flags = [*_common_flags(data), "--max-steps", "3", "--warmup-steps", "2", "--batch-size", "4", "--export", "off"]
    single = _cli(*flags, "--output-dir", str(tmp_path / "one"), cwd=tmp_path)
    assert single.returncode == 0, single.stderr[-3000:]
    threads = torch.get_num_threads()
    torch.set_num_threads(1 if threads > 1 else 2)
    try:  # the same process with another thread count: what float rounding alone changes (Adam amplifies it)
        other = _cli(*flags, "--output-dir", str(tmp_path / "threads"), cwd=tmp_path)
    finally:
        torch.set_num_threads(threads)
    assert other.returncode == 0, other.stderr[-3000:]
    double = _two_processes("-m", "endodac_recipe.train", *flags, "--output-dir", str(tmp_path / "two"), cwd=tmp_path)
    assert double.returncode == 0, double.stderr[-4000:]
    one = _trained(tmp_path / "one")
    relative = _relative_differences(one, _trained(tmp_path / "two"))
    rounding = _relative_differences(one, _trained(tmp_path / "threads"))
    assert set(relative) == {"depth", "pose", "position", "transform"}
    # The ResNets' BatchNorm layers take their statistics over both processes' halves of the batch
    # (SynchronisedBatchNorm2d): every network trains as in one process, within 1e-3 or within twice what another
    # thread count gives one process (measured 2e-3 for the pose net after 3 Adam steps; per-process BatchNorm
    # statistics gave 4e-2).
    for name, value in relative.items():
        assert value < max(1e-3, 2 * rounding[name]), (name, relative, rounding)


def test_resume_from_the_command_line_continues_and_re_exports(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = _cli(
        *_common_flags(data),
        "--max-steps",
        "2",
        "--warmup-steps",
        "1",
        "--evaluate",
        "on",
        "--output-dir",
        str(run),
        cwd=tmp_path,
    )
    assert first.returncode == 0, first.stderr[-3000:]
    # the evaluation after training: the paper's table printed and written, learned intrinsics in the export
    assert "| Abs Rel" in first.stdout and (run / "metrics.json").is_file() and (run / "metrics.md").is_file()
    # ... with the constant-depth floor on the same frames, and the plain sentence that the DepthNet was random
    depth = json.loads((run / "metrics.json").read_text())["depth"][0]
    floor = constant_floor_by_hand(data, height=64, width=96)
    assert depth["constant_depth_floor"].keys() == depth["metrics"].keys() == floor.keys()
    assert depth["constant_depth_floor"] == pytest.approx(floor, rel=1e-9, abs=1e-12)
    assert "| constant depth floor, synthetic (test) | " + f"{floor['abs_rel']:.3f}" in (run / "metrics.md").read_text()
    assert RANDOM_WEIGHTS_NOTE in first.stdout and RANDOM_WEIGHTS_NOTE in (run / "metrics.md").read_text()
    summary = json.loads((run / "training_summary.json").read_text())
    assert summary["note"] == RANDOM_WEIGHTS_NOTE
    assert summary["starts"] == "adapted" and "starts: adapted (the measured starts" in first.stdout
    # the preset the options started from (synthetic data, no --config: the quickstart), kept by a resume
    assert summary["preset"] == "quickstart" and first.stdout.startswith("preset quickstart:")
    exported = json.loads((run / "export" / "endodac_export.json").read_text())["adapters"]["default"]
    assert exported["intrinsics"] is not None and len(exported["intrinsics"]) == 4
    again = _cli("--output-dir", str(run), "--resume", "--max-steps", "3", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert load_checkpoint(RunFiles(run).checkpoint)["step"] == 3
    info = (run / "export" / "endodac_export.json").read_text()
    assert '"step": 3' in info
    resumed = json.loads((run / "training_summary.json").read_text())
    assert resumed["steps"] == 3 and resumed["preset"] == "quickstart" and resumed["starts"] == "adapted"
    # a run killed before its summary was written: resumed, it says the preset is not known
    (run / "training_summary.json").unlink()
    assert _cli("--output-dir", str(run), "--resume", "--max-steps", "4", cwd=tmp_path).returncode == 0
    assert json.loads((run / "training_summary.json").read_text())["preset"] == UNRECORDED_PRESET
    changed = _cli("--output-dir", str(run), "--resume", "--max-steps", "5", "--lr", "0.5", cwd=tmp_path)
    assert changed.returncode != 0 and "other options" in changed.stderr


def test_a_refused_resume_leaves_the_run_folder_untouched(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(tiny_config(data, run, max_steps=1), quiet=True)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"other options \(batch_size: 2 -> 4\)"):
        train(tiny_config(data, run, max_steps=2, batch_size=4, resume=True), quiet=True)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    # so the run's own options still resume it
    assert train(tiny_config(data, run, max_steps=2, resume=True), quiet=True).steps == 2


def test_a_run_written_before_the_option_groups_resumes(data: Path, tmp_path: Path) -> None:
    run = RunFiles(tmp_path / "run")
    config = tiny_config(data, run.root, max_steps=1)
    train(config, quiet=True)
    # as written before the groups: config.yaml and the checkpoint's config both flat (`backbone: vits`)
    flat = config.flat()
    assert "backbone" in flat and "model" not in flat
    run.config.write_text(yaml.safe_dump(flat, sort_keys=False))
    state = load_checkpoint(run.checkpoint)
    save_checkpoint(run.checkpoint, {**state, "config": flat})
    resumed, preset = resolve_arguments(
        train_parser().parse_args(["--output-dir", str(run.root), "--resume", "--max-steps", "2"])
    )
    assert preset == "resume" and resumed == config.with_options(resume=True, max_steps=2)
    with pytest.raises(ValueError, match=r"other options \(batch_size: 2 -> 4\)"):
        train(resumed.with_options(batch_size=4), quiet=True)
    assert train(resumed, quiet=True).steps == 2
    # the resumed run writes config.yaml flat and its checkpoint's config by group; both read back alike
    written = yaml.safe_load(run.config.read_text())
    assert written["backbone"] == "vits" and written["data"] == "synthetic" and "model" not in written
    saved = load_checkpoint(run.checkpoint)["config"]
    assert saved["model"]["backbone"] == "vits" and saved["data"]["kind"] == "synthetic"
    assert RunFiles(run.root).read_config() == config.with_options(max_steps=2)
    assert TrainConfig.from_dict(saved) == RunFiles(run.root).read_config().with_options(resume=True)


def test_stale_temporary_files_are_removed_on_start_and_on_resume(data: Path, tmp_path: Path) -> None:
    run = RunFiles(tmp_path / "run")
    # as left by a process killed in the middle of its first checkpoint and of writing the base
    for path in (run.checkpoint, run.base_weights):
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.parent / f".{path.name}.k9x2ab.tmp").write_bytes(b"half a file")
    (run.checkpoint.parent / "notes.txt").write_text("not ours")
    train(tiny_config(data, run.root, max_steps=1), quiet=True)
    assert not list(run.root.rglob("*.tmp")) and (run.checkpoint.parent / "notes.txt").is_file()
    (run.checkpoint.parent / ".last.pt.q81zz0.tmp").write_bytes(b"half a file")
    train(tiny_config(data, run.root, max_steps=2, resume=True), quiet=True)
    assert not list(run.root.rglob("*.tmp"))


@pytest.mark.slow  # two processes through torchrun: 1-1.5 minutes on 2 cores
def test_every_process_draws_new_augmentation_each_epoch(tmp_path: Path) -> None:
    from endodac_recipe.data import ensure_synthetic_dataset
    from endodac_recipe.data.synthetic import SyntheticConfig
    from recipe_fixtures import TINY_SYNTHETIC

    # 2 training sequences of 8 frames: 12 samples, 3 global batches of 4 per epoch; 4 steps reach epoch 1.
    small = ensure_synthetic_dataset(tmp_path / "data", SyntheticConfig(**{**TINY_SYNTHETIC, "num_frames": 32}))
    script = tmp_path / "record_draws.py"
    script.write_text(
        "import os, sys\n"
        "from endodac_recipe.data.frames import TrainFrameDataset\n"
        "draw = TrainFrameDataset._rng\n"
        "def record(self, index):\n"
        "    with open(os.environ['DRAWS'] + '.' + os.environ.get('RANK', '0'), 'a') as f:\n"
        "        f.write(f'{self.epoch} {index}\\n')\n"
        "    return draw(self, index)\n"
        "TrainFrameDataset._rng = record\n"
        "from endodac_recipe.train import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    flags = [
        *_common_flags(small),
        "--max-steps",
        "4",
        "--warmup-steps",
        "2",
        "--batch-size",
        "4",
        "--export",
        "off",
        "--lighting",
        "off",
        "--output-dir",
        str(tmp_path / "run"),
    ]
    result = _two_processes(str(script), *flags, cwd=tmp_path, DRAWS=str(tmp_path / "draws"))
    assert result.returncode == 0, result.stderr[-4000:]
    assert sorted(p.name for p in tmp_path.glob("draws.*")) == ["draws.0", "draws.1"]  # two processes loaded data
    for rank in ("0", "1"):
        draws = [tuple(map(int, line.split())) for line in (tmp_path / f"draws.{rank}").read_text().splitlines()]
        assert {epoch for epoch, _ in draws} == {0, 1}, (rank, draws)


def _random_bytes(path: Path) -> None:
    path.write_bytes(bytes(range(256)) * 8)


def _bare_tensor(path: Path) -> None:
    torch.save(torch.zeros(3), path)


def _code(path: Path) -> None:
    torch.save({"weights": _RunsCode(str(path) + ".ran")}, path)


class _RunsCode:
    """Unpickling this would create a file: a checkpoint that runs code."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize(
    "make, message",
    [
        (_random_bytes, "is not a Depth Anything checkpoint: not a file written by torch.save"),
        (_bare_tensor, "is not a Depth Anything checkpoint: it holds a Tensor, not a state dict"),
        (_code, "holds objects other than tensors and was not unpickled for safety"),
    ],
)
def test_weights_that_are_not_a_checkpoint_are_named(data: Path, tmp_path: Path, make, message: str) -> None:
    weights = tmp_path / "depth_anything_vits14.pth"
    make(weights)
    with pytest.raises(ValueError, match=f"{weights}.* {message}"):
        train(tiny_config(data, tmp_path / "run", weights=str(weights)), quiet=True)
    assert not (tmp_path / "run").exists() and not Path(str(weights) + ".ran").exists()


def test_weights_that_run_code_end_the_command_with_one_line(data: Path, tmp_path: Path) -> None:
    weights = tmp_path / "depth_anything_vits14.pth"
    _code(weights)
    result = _cli(*_common_flags(data), "--weights", str(weights), "--output-dir", str(tmp_path / "run"), cwd=tmp_path)
    line = no_traceback_one_line(result.stderr)
    assert result.returncode == 2 and line.startswith(f"error: {weights} holds objects other than tensors"), (
        result.stderr
    )
    assert not (tmp_path / "run").exists() and not Path(str(weights) + ".ran").exists()


def test_a_checkpoint_from_before_the_fused_kernel_resumes_as_one_from_now(data: Path, tmp_path: Path) -> None:
    """A checkpoint written before the fused AdamW and the channels-last conv weights (its groups say
    ``fused: None``, its moments are NCHW) continues exactly as today's checkpoint of the same run: the
    trainer keeps its own kernel choice and copies each moment into its parameter's layout (the fused CPU
    kernel pairs elements in memory order, so an NCHW moment would silently give another update)."""
    train(tiny_config(data, tmp_path / "now", max_steps=2), quiet=True)
    shutil.copytree(tmp_path / "now", tmp_path / "old")
    old = RunFiles(tmp_path / "old")
    state = load_checkpoint(old.checkpoint)
    relaid = 0
    for saved in state["optimizers"].values():
        for group in saved["param_groups"]:
            group["fused"] = None
        for slots in saved["state"].values():
            for key in ("exp_avg", "exp_avg_sq"):
                nchw = slots[key].contiguous()
                relaid += nchw.stride() != slots[key].stride()
                slots[key] = nchw
    assert relaid > 0, "the checkpoint holds no channels-last moment: nothing would be tested"
    save_checkpoint(old.checkpoint, state)
    for name in ("now", "old"):
        train(tiny_config(data, tmp_path / name, max_steps=3, resume=True), quiet=True)
    a, b = _trained(tmp_path / "now"), _trained(tmp_path / "old")
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"{len(different)} tensors differ after resuming the old checkpoint, e.g. {different[:3]}"
    fused = {g["fused"] for s in load_checkpoint(old.checkpoint)["optimizers"].values() for g in s["param_groups"]}
    assert fused == {True if fused_adamw_runs_on(torch.device("cpu")) else None}


def test_decoders_start_from_the_weights_files_head_and_a_resume_keeps_them(data: Path, tmp_path: Path) -> None:
    """--decoder-init depth-anything on a file in the official layout; the pose options travel with the run."""
    from endodac_recipe.models import build_depth_net, depth_anything_state_dict

    torch.manual_seed(3)
    weights = tmp_path / "depth_anything_vits14.pth"
    torch.save(depth_anything_state_dict(build_depth_net("vits", "v1", vit_size=(56, 84))), weights)
    run = RunFiles(tmp_path / "run")
    options = dict(weights=str(weights), lighting=False, decoder_init="depth-anything")
    pose_options = dict(pose_input_order="temporal", pose_scale=0.01, principal_point="bounded")
    config = tiny_config(data, run.root, max_steps=1, **pose_options, **options)
    result = train(config, quiet=True)
    calibration = json.loads(run.decoder_calibration.read_text())
    assert len(calibration["medians"]) == len(calibration["spreads"]) == 4 and calibration["frames"] > 1
    head = result.system.depth.base_model.model.depth_head
    for wrapper, spread in zip(head.decoders(), calibration["spreads"]):
        decoder = wrapper.modules_to_save["default"]  # the trained copy PEFT keeps (modules_to_save)
        # one AdamW step of lr 1e-4 moves a weight by about 1e-4: the copies are still the head's
        torch.testing.assert_close(decoder.head[0].weight, head.scratch.output_conv1.weight, atol=3e-4, rtol=0)
        assert torch.allclose(decoder.head[4].weight * spread, head.scratch.output_conv2[2].weight, atol=3e-3)
    before = run.decoder_calibration.read_bytes()
    resumed = train(config.with_options(resume=True, max_steps=2), quiet=True)
    assert resumed.steps == 2 and run.decoder_calibration.read_bytes() == before
    trained, _ = RunFiles(run.root).load()
    pose = trained.pose
    assert (pose.input_order, pose.pose_scale, pose.principal_point) == ("temporal", 0.01, "bounded")
    # ... and with its export: the loaded Pose-Intrinsics net is the trained one, options included
    from endodac_recipe.artifacts.reader import load_model
    from endodac_recipe.artifacts.writer import export_run

    loaded = load_model(export_run(run.root, tmp_path / "export"))
    assert (loaded.pose.input_order, loaded.pose.pose_scale, loaded.pose.principal_point) == (
        "temporal",
        0.01,
        "bounded",
    )
    frames = torch.rand(2, 2, 3, 64, 96)
    pose.eval()
    expected, got = pose(frames[0], frames[1], False), loaded.pose(frames[0], frames[1], False)
    torch.testing.assert_close(got.T, expected.T)
    torch.testing.assert_close(got.K, expected.K)


def test_warm_started_runs_of_one_seed_share_their_frozen_base(data: Path, tmp_path: Path) -> None:
    """Decoders warm-started on other frames (``--decoder-init depth-anything``) live in the adapter's trained
    copies: the run folders keep the random base as drawn, byte for byte the same, and each run reloads as it
    trained."""
    from endodac_recipe.data import SyntheticConfig, ensure_synthetic_dataset
    from recipe_fixtures import TINY_SYNTHETIC

    other = ensure_synthetic_dataset(tmp_path / "other", SyntheticConfig(**{**TINY_SYNTHETIC, "seed": 5}))
    results = {}
    for name, frames in (("a", data), ("b", other)):
        config = tiny_config(frames, tmp_path / name, max_steps=1, decoder_init="depth-anything")
        results[name] = train(config, quiet=True)
    calibrations = [json.loads(RunFiles(tmp_path / n).decoder_calibration.read_text()) for n in "ab"]
    assert calibrations[0]["medians"] != calibrations[1]["medians"]  # other frames, another warm start
    bases = [RunFiles(tmp_path / n).base_weights.read_bytes() for n in "ab"]
    assert bases[0] == bases[1]
    frames = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    for name in "ab":
        reloaded, _ = RunFiles(tmp_path / name).load()
        for net in (reloaded.depth, results[name].system.depth):
            net.eval()
        with torch.no_grad():
            want = results[name].system.depth(frames, mode="multiscale").disparities
            got = reloaded.depth(frames, mode="multiscale").disparities
        for w, g in zip(want, got):
            torch.testing.assert_close(g, w)


def test_depth_start_holds_the_depth_net_while_the_pose_learns_and_then_trains_it(data: Path, tmp_path: Path) -> None:
    """``--depth-start 2``: steps 1-2 change the pose net and leave every DepthNet tensor as it was (the DV-LoRA
    schedule waits), step 3 trains the adapter; a resume keeps the schedule; the oracle, with no pose net, refuses."""
    steps = dict(max_steps=3, warmup_steps=1, depth_start=2, lighting=False)
    config = tiny_config(data, tmp_path / "run", **steps)
    before = _initial_state(config)
    held = train(config, stop_after=2, quiet=True)
    system, _, saved = load_trained_system(tmp_path / "run")
    changed = _changed_groups(before, system)
    assert {group for group, values in changed.items() if True in values} == {"pose"}, changed
    assert held.phase == "lora" and saved["phases"]["num_steps"] == 0  # the DepthNet has not taken a step
    resumed = train(tiny_config(data, tmp_path / "run", resume=True, **steps), quiet=True)
    system, _, saved = load_trained_system(tmp_path / "run")
    changed = _changed_groups(before, system)
    assert resumed.steps == 3 and saved["phases"]["num_steps"] == 1 and resumed.phase == "vector"
    assert True in changed["B"] and True in changed["decoders"]  # its first step: the warm-up's A, B (B from 0)
    with pytest.raises(ValueError, match="--motion ground-truth has no pose net"):
        tiny_config(data, tmp_path / "oracle", motion="ground-truth", intrinsics="given", depth_start=2)
    with pytest.raises(ValueError, match="it would never train"):
        tiny_config(data, tmp_path / "never", max_steps=3, depth_start=3)
