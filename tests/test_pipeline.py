"""End to end on a tiny synthetic run: train → evaluate → export → load → infer; named adapters; errors; what
training writes for the stages after it (the run's description), read back without the training data, and run
folders in the layout from before it."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from endodac_recipe.artifacts import ExportError, export_run, load_model
from endodac_recipe.config import RANDOM_WEIGHTS_NOTE, DataOptions, ModelOptions
from endodac_recipe.evaluation import predict_scaled_disparity, score_model
from endodac_recipe.inference.depth_files import load_depth_png16, read_ply
from endodac_recipe.inference.predict import InputError, infer_depth
from endodac_recipe.objective import VERDICT_SCALES, IntrinsicsVerdict
from endodac_recipe.pipeline import train_evaluate_export
from endodac_recipe.run_folder import RunDescription, RunFolder
from endodac_recipe.training.trainer import train
from recipe_fixtures import (
    CommandResult,
    constant_floor_by_hand,
    no_traceback_one_line,
    run_command,
    tiny_config,
    tiny_synthetic,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_synthetic(tmp_path_factory.mktemp("synthetic") / "data")


@pytest.fixture(scope="module")
def runs(data: Path, tmp_path_factory) -> Iterator[dict[str, Path]]:
    """Two short runs over the same frozen base: two 'endoscopes'."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, lr in (("a", 2e-4), ("b", 5e-3)):
        # Same seed, so the same random base DepthNet; another learning rate gives another adapter.
        # "a" states how well its frames determine the focal lengths it learned (the intrinsics verdict), "b" not
        config = tiny_config(data, root / name, max_steps=3, warmup_steps=2, lr=lr, intrinsics_verdict=name == "a")
        train(config, quiet=True)
        out[name] = root / name
    yield out
    shutil.rmtree(root, ignore_errors=True)  # ~1 GB of checkpoints; the disk is shared with the rest of the suite


def test_the_intrinsics_verdict_reaches_the_summary_the_metrics_the_export_and_the_card(
    runs: dict[str, Path], data: Path, tmp_path: Path
) -> None:
    run = runs["a"]
    verdict = RunDescription.read(run / "run_description.json").intrinsics_verdict
    assert isinstance(verdict, IntrinsicsVerdict) and verdict.pairs > 0 and verdict.text.startswith("fx, fy")
    assert verdict.determined == (verdict.bound_pct is not None)
    assert [k for k, _ in verdict.landscape] == sorted({*VERDICT_SCALES, 1.0})
    assert json.loads((run / "training_summary.json").read_text())["intrinsics_verdict"] == verdict.text
    # beside the intrinsics error in the evaluation (the synthetic data's K is known)
    report = score_model(load_model(run), "synthetic", data, tmp_path / "eval", label="a", meta={}, quiet=True)
    metrics = json.loads(report.json_path.read_text())
    assert metrics["intrinsics"]["parameters"]["fx"]["reference"] is not None  # the error is measured there
    assert metrics["intrinsics_verdict"] == verdict.to_dict()
    section = report.markdown[report.markdown.index("## Intrinsics") :]
    assert f"- What the training video determines: {verdict.text}." in section
    # in the export and its model card, and back from the export
    export_run(run, tmp_path / "export", merge=False)
    entry = json.loads((tmp_path / "export" / "endodac_export.json").read_text())["adapters"]["default"]
    assert IntrinsicsVerdict.from_dict(entry["intrinsics_verdict"]) == verdict
    assert f"  - learned intrinsics: {verdict.text}" in (tmp_path / "export" / "README.md").read_text()
    assert load_model(tmp_path / "export").intrinsics_verdict == verdict
    # --intrinsics-verdict off: none anywhere
    assert RunDescription.read(runs["b"] / "run_description.json").intrinsics_verdict is None
    assert "intrinsics_verdict" not in json.loads((runs["b"] / "training_summary.json").read_text())


def _video(path: Path, frames: int = 4, size: tuple[int, int] = (128, 160)) -> Path:
    import av

    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height = size[1], size[0]
        stream.pix_fmt = "yuv420p"
        for _ in range(frames):
            frame = av.VideoFrame.from_ndarray(rng.integers(0, 255, (*size, 3), dtype=np.uint8), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return path


def _cli(module: str, *args: str, cwd: Path) -> CommandResult:
    return run_command(module, *args, cwd=cwd)


def test_evaluate_export_load_infer(runs: dict[str, Path], data: Path, tmp_path: Path) -> None:
    run = runs["a"]
    result = _cli("evaluate", "--run", str(run), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    depth = metrics["depth"][0]
    assert set(depth["metrics"]) == {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}
    assert depth["protocol"]["max_depth"] == 150.0 and depth["protocol"]["median_scaling"] is True
    assert depth["n_frames"] > 0 and all(np.isfinite(list(depth["metrics"].values())))
    assert [p["name"] for p in metrics["pose"]] == ["Seq.1", "Seq.2"]
    params = metrics["intrinsics"]["parameters"]
    assert [params[k]["reference"] for k in ("fx", "fy", "cx", "cy")] == pytest.approx([0.82, 1.02, 0.5, 0.5])
    table = (run / "metrics.md").read_text()
    assert "| Abs Rel" in table and "150 mm" in table
    # the constant-depth floor on the same frames, and the sentence saying the DepthNet started random
    floor = constant_floor_by_hand(data, height=64, width=96)
    assert depth["constant_depth_floor"].keys() == depth["metrics"].keys()
    assert depth["constant_depth_floor"] == pytest.approx(floor, rel=1e-9, abs=1e-12)
    assert (
        "| constant depth floor, synthetic (test) | "
        + " | ".join(f"{floor[k]:.3f}" for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"))
        + " |"
        in table
    )
    assert RANDOM_WEIGHTS_NOTE in table and metrics["notes"] == [RANDOM_WEIGHTS_NOTE]

    export = tmp_path / "export"
    result = _cli("export", "--run", str(run), "--output", str(export), "--merge", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "adapter_model.safetensors" in result.stdout and "MB" in result.stdout  # sizes printed
    adapter = load_file(export / "adapters" / "default" / "adapter_model.safetensors")
    allowed = (".dvlora_A", ".dvlora_B", ".dvlora_u", ".dvlora_v", ".dvlora_neck.", ".conv_depth_")
    assert adapter and all(any(m in k for m in allowed) for k in adapter), [
        k for k in adapter if not any(m in k for m in allowed)
    ]
    assert any(".conv_depth_1." in k for k in adapter) and not any(".default" in k for k in adapter)
    assert (export / "README.md").read_text().count("## ") >= 4

    images = torch.stack(
        [torch.from_numpy(np.asarray(_frame(i), dtype=np.float32) / 255).permute(2, 0, 1) for i in range(3)]
    )
    trained = load_model(run)  # straight from the run
    exported = load_model(export)
    merged = load_model(export, merged=True)
    with torch.no_grad():
        reference = predict_scaled_disparity(trained, images)
        assert (predict_scaled_disparity(exported, images) - reference).abs().max() <= 1e-5 * reference.abs().max()
        assert (predict_scaled_disparity(merged, images) - reference).abs().max() <= 1e-4 * reference.abs().max()

    video = _video(tmp_path / "clip.mp4")
    out = tmp_path / "infer"
    result = _cli(
        "infer",
        "--model",
        str(export),
        "--input",
        str(video),
        "--output",
        str(out),
        "--ply",
        "--video",
        "--format",
        "png",
        "npy",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "frames/s" in result.stdout
    depths = sorted(out.glob("*_depth.npy"))
    assert len(depths) == 4 and len(sorted(out.glob("*_preview.png"))) == 4
    png = load_depth_png16(out / "000000_depth.png")
    npy = np.load(depths[0])
    assert png.shape == npy.shape == (128, 160) and np.allclose(png, npy, atol=0.01)
    cloud = read_ply(out / "000000.ply")
    assert cloud.points.shape == (128 * 160, 3) and cloud.colors.shape == (128 * 160, 3)
    assert np.allclose(cloud.points[:, 2], npy.reshape(-1), rtol=1e-4)
    assert (out / "side_by_side.mp4").stat().st_size > 0

    # the same frames through the Python API from the run give the same depth as from the export
    again = infer_depth(trained, video, tmp_path / "again", formats=("npy",), preview=False, quiet=True)
    assert again.frames == 4
    assert np.allclose(np.load(tmp_path / "again" / "000000_depth.npy"), npy, rtol=1e-5)


def _frame(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)


def test_merged_file_loads_without_peft_beyond_architecture(runs: dict[str, Path], tmp_path: Path) -> None:
    import dvlora
    from endodac_recipe.artifacts.layout import depth_net_from_description

    export = export_run(runs["a"], tmp_path / "export", merge=True)
    info = json.loads((export / "endodac_export.json").read_text())
    net = depth_net_from_description(info["depth_net"])
    dvlora.attach_conv_necks(net, dvlora.DVLoraConfig(**info["merged"]["default"]["conv_neck"]))
    state = load_file(export / info["merged"]["default"]["path"])
    net.load_state_dict(state, strict=True)
    assert not any("dvlora_" in k or "base_layer" in k or "modules_to_save" in k for k in state)
    assert not any(isinstance(m, dvlora.DVLoraTunerLayer) for m in net.modules())


def test_two_adapters_share_one_depthnet_and_infer_picks_one(runs: dict[str, Path], tmp_path: Path) -> None:
    export = tmp_path / "export"
    export_run(runs["a"], export, adapter_name="endoscope_a")
    export_run(runs["b"], export, adapter_name="endoscope_b")
    info = json.loads((export / "endodac_export.json").read_text())
    assert set(info["adapters"]) == {"endoscope_a", "endoscope_b"}
    image = tmp_path / "frame.png"
    from PIL import Image

    Image.fromarray(_frame(0)).save(image)
    outs = {}
    for name in ("endoscope_a", "endoscope_b"):
        result = _cli(
            "infer",
            "--model",
            str(export),
            "--input",
            str(image),
            "--output",
            str(tmp_path / name),
            "--adapter",
            name,
            "--format",
            "npy",
            cwd=tmp_path,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        outs[name] = np.load(tmp_path / name / "frame_depth.npy")
    assert not np.allclose(outs["endoscope_a"], outs["endoscope_b"])
    model = load_model(export, adapter="endoscope_a")
    model.set_adapter("endoscope_b")  # switches the DV-LoRA adapter and that endoscope's Pose-Intrinsics net
    single = load_model(runs["b"])
    for (name, p), q in zip(model.pose.state_dict().items(), single.pose.state_dict().values()):
        assert torch.equal(p, q), name
    x = torch.from_numpy(np.asarray(_frame(0), dtype=np.float32) / 255).permute(2, 0, 1)[None]
    with torch.no_grad():
        assert torch.allclose(predict_scaled_disparity(model, x), predict_scaled_disparity(single, x), rtol=1e-5)
    with pytest.raises(ExportError, match="already has an adapter named"):
        export_run(runs["a"], export, adapter_name="endoscope_a")


def test_export_of_another_architecture_is_refused(runs: dict[str, Path], data: Path, tmp_path: Path) -> None:
    export = export_run(runs["a"], tmp_path / "export")
    other = tiny_config(data, tmp_path / "other", max_steps=1, vit_height=42, vit_width=70)
    train(other, quiet=True)
    with pytest.raises(ExportError, match="another DepthNet"):
        export_run(tmp_path / "other", export, adapter_name="other")
    # same architecture, another random base (another seed): refused too
    train(tiny_config(data, tmp_path / "seed", max_steps=1, seed=99), quiet=True)
    with pytest.raises(ExportError, match="another DepthNet"):
        export_run(tmp_path / "seed", export, adapter_name="seed")
    # an adapter folder copied into an export of another architecture fails on load, naming the layer
    info = json.loads((export / "endodac_export.json").read_text())
    info["depth_net"]["encoder"]["embed_dim"] = 192
    info["depth_net"]["encoder_name"] = None
    (export / "endodac_export.json").write_text(json.dumps(info))
    with pytest.raises(ExportError, match="does not fit the DepthNet"):
        load_model(export)


def test_missing_files_and_undecodable_video(runs: dict[str, Path], tmp_path: Path) -> None:
    export = export_run(runs["a"], tmp_path / "export")
    broken = tmp_path / "broken"
    shutil.copytree(export, broken)
    (broken / "adapters" / "default" / "adapter_model.safetensors").unlink()
    with pytest.raises(ExportError, match="adapter_model.safetensors"):
        load_model(broken)
    run_copy = tmp_path / "run_copy"
    shutil.copytree(runs["a"], run_copy)
    (run_copy / "checkpoints" / "last.pt").unlink()
    with pytest.raises(FileNotFoundError, match="last.pt"):
        load_model(run_copy)
    with pytest.raises(ExportError, match="neither an EndoDAC export"):
        load_model(tmp_path)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x01not a video" * 100)
    with pytest.raises(InputError, match="cannot decode video"):
        infer_depth(load_model(export), bad, tmp_path / "out", quiet=True)
    result = _cli("infer", "--model", str(export), "--input", str(bad), "--output", str(tmp_path / "o"), cwd=tmp_path)
    assert result.returncode == 2 and "cannot decode video" in result.stderr


def test_every_command_has_help(tmp_path: Path) -> None:
    for module in ("train", "evaluate", "export", "infer", "prepare"):
        result = _cli(module, "--help", cwd=tmp_path)
        assert result.returncode == 0 and "usage" in result.stdout.lower(), (module, result.stderr[-1000:])


def _pose_net_intrinsics_by_hand(run: Path, data: Path) -> np.ndarray:
    """Mean normalised K of the run's Pose-Intrinsics net over every training sample's pairs [f, 0]."""
    from endodac_recipe.data import build_train_dataset

    system, _ = RunFolder(run).load()
    dataset = build_train_dataset("synthetic", data, height=64, width=96, frame_ids=(0, -1, 1), augment=False)
    assert len(dataset) <= 32  # so every sample is among the ones averaged
    rows = []
    with torch.no_grad():
        for i in range(len(dataset)):
            color = dataset[i].color
            for j in (1, 2):
                K = system.pose(color[j][None], color[0][None]).K[0].double()
                rows.append([K[0, 0] / 96, K[1, 1] / 64, K[0, 2] / 96, K[1, 2] / 64])
    return np.array(rows).mean(axis=0)


def test_an_unevaluated_run_exports_the_pose_nets_intrinsics(runs: dict[str, Path], data: Path, tmp_path: Path) -> None:
    # the runs were trained with --evaluate off: nothing was evaluated, yet the export knows its K
    export = export_run(runs["a"], tmp_path / "export")
    intrinsics = json.loads((export / "endodac_export.json").read_text())["adapters"]["default"]["intrinsics"]
    expected = _pose_net_intrinsics_by_hand(runs["a"], data)
    assert intrinsics == pytest.approx(expected.tolist(), rel=1e-5)
    from PIL import Image

    Image.fromarray(_frame(0)).save(tmp_path / "frame.png")
    result = _cli(
        "infer",
        "--model",
        str(export),
        "--input",
        str(tmp_path / "frame.png"),
        "--output",
        str(tmp_path / "out"),
        "--ply",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert read_ply(tmp_path / "out" / "frame.ply").points.shape == (64 * 96, 3)


def test_a_run_folders_metrics_json_does_not_give_the_models_intrinsics(
    runs: dict[str, Path], data: Path, tmp_path: Path
) -> None:
    # a resumed run folder can hold the previous run's metrics.json: its intrinsics are not this model's
    run = tmp_path / "run"
    shutil.copytree(runs["a"], run)
    stale = {"intrinsics": {"parameters": {k: {"mean": 9.0} for k in ("fx", "fy", "cx", "cy")}}}
    (run / "metrics.json").write_text(json.dumps(stale))
    model = load_model(run)
    assert model.intrinsics == pytest.approx(_pose_net_intrinsics_by_hand(run, data).tolist(), rel=1e-5)


def test_infer_errors_name_the_file_without_a_traceback(runs: dict[str, Path], tmp_path: Path) -> None:
    export = export_run(runs["a"], tmp_path / "export")
    from PIL import Image

    Image.fromarray(_frame(0)).save(tmp_path / "frame.png")
    taken = tmp_path / "taken.png"
    taken.write_bytes(b"a file, not a folder")
    result = _cli(
        "infer", "--model", str(export), "--input", str(tmp_path / "frame.png"), "--output", str(taken), cwd=tmp_path
    )
    line = no_traceback_one_line(result.stderr)
    assert result.returncode == 2 and f"--output {taken} is a file" in line, result.stderr
    adapter = export / "adapters" / "default" / "adapter_model.safetensors"
    adapter.write_bytes(adapter.read_bytes()[: adapter.stat().st_size // 2])
    with pytest.raises(ExportError, match=f"{adapter} is not a readable safetensors file"):
        load_model(export)
    result = _cli(
        "infer",
        "--model",
        str(export),
        "--input",
        str(tmp_path / "frame.png"),
        "--output",
        str(tmp_path / "out"),
        cwd=tmp_path,
    )
    line = no_traceback_one_line(result.stderr)
    assert result.returncode == 2 and f"{adapter} is not a readable safetensors file" in line, result.stderr


@pytest.fixture(scope="module")
def linear_run(data: Path, tmp_path_factory) -> Iterator[Path]:
    """A run without ConvNeck (``--conv-neck off``): its DepthNet adapter is exactly a LoRA adapter."""
    root = tmp_path_factory.mktemp("linear")
    train(tiny_config(data, root / "run", max_steps=2, warmup_steps=1, lr=5e-3, conv_neck=False), quiet=True)
    yield root / "run"
    shutil.rmtree(root, ignore_errors=True)


def test_export_as_lora_loads_as_plain_peft_lora_and_predicts_the_same(
    linear_run: Path, runs: dict[str, Path], tmp_path: Path, capsys
) -> None:
    from peft import PeftModel

    from endodac_recipe.artifacts.layout import depth_net_from_description
    from endodac_recipe.cli.export import main as export_main

    refused = tmp_path / "refused"
    assert export_main(["--run", str(runs["a"]), "--output", str(refused), "--as-lora"]) == 2
    message = capsys.readouterr().err
    assert "ConvNeck blocks after" in message and "--conv-neck off" in message, message
    assert not refused.exists()  # refused before anything is written

    export = tmp_path / "export"
    assert export_main(["--run", str(linear_run), "--output", str(export), "--as-lora"]) == 0
    info = json.loads((export / "endodac_export.json").read_text())
    lora = export / info["adapters"]["default"]["lora"]
    assert json.loads((lora / "adapter_config.json").read_text())["peft_type"] == "LORA"
    assert info["adapters"]["default"]["lora"] in (export / "README.md").read_text()

    def base_net() -> torch.nn.Module:
        net = depth_net_from_description(info["depth_net"])
        net.load_state_dict(load_file(export / info["base"]["file"]), strict=True)
        return net.eval()

    as_lora = PeftModel.from_pretrained(base_net(), str(lora)).eval()
    assert type(as_lora.base_model).__name__ == "LoraModel"
    x = torch.from_numpy(np.asarray(_frame(0), dtype=np.float32) / 255).permute(2, 0, 1)[None]
    with torch.no_grad():
        expected = load_model(export).depth(x, mode="multiscale").disparities[0]  # the DV-LoRA adapter
        got = as_lora(x, mode="multiscale").disparities[0]
        base = base_net()(x, mode="multiscale").disparities[0]
    assert (expected - base).abs().max() > 1e-4  # the adapter (DV-LoRA and decoders) changed the prediction
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-6)


def test_evaluate_refuses_a_ground_truth_file_that_does_not_match_the_split(
    runs: dict[str, Path], data: Path, tmp_path: Path
) -> None:
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    exported = np.load(copy / "splits" / "gt_depths.npz")["data"]  # the generator's own, one map per test frame
    frames = len((copy / "splits" / "test_files.txt").read_text().split()) // 3
    assert exported.shape[0] == frames
    np.savez(copy / "splits" / "gt_depths.npz", data=exported[:-2])  # two maps short
    result = _cli("evaluate", "--run", str(runs["a"]), "--data", "synthetic", "--data-path", str(copy), cwd=tmp_path)
    assert result.returncode != 0
    message = no_traceback_one_line(result.stderr)
    assert f"holds {frames - 2} depth maps" in message and f"has {frames} frames" in message
    assert "gt_depths.npz" in message and "re-export" in message
    np.savez(copy / "splits" / "gt_depths.npz", data=exported[:, ::2, ::2])  # the right count, another size
    result = _cli("evaluate", "--run", str(runs["a"]), "--data", "synthetic", "--data-path", str(copy), cwd=tmp_path)
    assert result.returncode != 0 and "depth maps but the frames of" in no_traceback_one_line(result.stderr)


# ------------------------------------------------------------------------------ the run's description
def test_a_description_reads_back_and_takes_the_default_of_a_field_newer_than_its_file(tmp_path: Path) -> None:
    description = RunDescription.of_options(
        DataOptions(height=64, width=96), ModelOptions(vit_height=56, vit_width=84), step=3, intrinsics=(1, 2, 3, 4)
    )
    assert description.input_size == (64, 96) and description.vit_size == (56, 84) and description.random_weights
    description.save(tmp_path / "run_description.json")
    assert RunDescription.read(tmp_path / "run_description.json") == description
    older = description.to_dict()
    del older["intrinsics"]  # a file written before the field existed
    older["later"] = "a field this code does not know"
    assert RunDescription.from_dict(older) == dataclasses.replace(description, intrinsics=None)
    (tmp_path / "other.json").write_text(json.dumps({"format": "endodac-export/1"}))
    with pytest.raises(ValueError, match="not a readable run description"):
        RunDescription.read(tmp_path / "other.json")


def test_training_describes_its_model_in_the_run_folder(runs: dict[str, Path]) -> None:
    run = runs["a"]
    description = RunDescription.read(RunFolder(run).description)
    assert description.step == 3 and description.input_size == (64, 96) and description.vit_size == (56, 84)
    assert (description.min_depth, description.max_depth) == (0.1, 150.0)
    assert (description.backbone, description.adapter, description.data) == ("vits", "dvlora", "synthetic")
    assert description.intrinsics is not None and len(description.intrinsics) == 4
    trained, _ = RunFolder(run).load()
    assert trained.description == description  # read back, not measured again
    loaded = load_model(run)
    assert loaded.intrinsics == description.intrinsics and loaded.input_size == (64, 96)


def test_a_run_folder_from_before_the_description_still_loads_and_exports(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """Today's layout without run_description.json (a run written before it existed): its description comes from
    config.yaml, its intrinsics are measured on its training frames as before, and it exports the same."""
    run = runs["a"]
    written = RunDescription.read(RunFolder(run).description)
    old = tmp_path / "old"
    shutil.copytree(run, old, ignore=shutil.ignore_patterns("export", "tensorboard"))
    RunFolder(old).description.unlink()
    loaded = load_model(old)
    assert loaded.input_size == written.input_size and (loaded.min_depth, loaded.max_depth) == (0.1, 150.0)
    assert loaded.intrinsics == pytest.approx(written.intrinsics, rel=1e-5)
    entry = json.loads((export_run(old, tmp_path / "export") / "endodac_export.json").read_text())["adapters"]
    entry = entry["default"]
    assert entry["intrinsics"] == pytest.approx(written.intrinsics, rel=1e-5)
    assert entry["input_size"] == list(written.input_size) and entry["step"] == written.step == 3
    assert (entry["kind"], entry["data"], entry["lighting"], entry["intrinsics_mode"]) == (
        written.adapter,
        written.data,
        written.lighting,
        written.intrinsics_mode,
    )
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = predict_scaled_disparity(loaded, images)
        got = predict_scaled_disparity(load_model(tmp_path / "export"), images)
    assert (got - expected).abs().max() <= 1e-5 * expected.abs().max()
    # a description of another step than the checkpoint's (a resumed run that stopped early) is not this model's
    dataclasses.replace(written, step=written.step + 5, intrinsics=(9.0, 9.0, 9.0, 9.0)).save(
        RunFolder(old).description
    )
    assert load_model(old).intrinsics == pytest.approx(written.intrinsics, rel=1e-5)


def test_the_pipeline_measures_the_intrinsics_once_and_the_export_reads_them(
    data: Path, tmp_path: Path, monkeypatch
) -> None:
    """Training measures K at its end; evaluation and the export read it (the training data is not read again)."""
    import endodac_recipe.run_folder.intrinsics as intrinsics
    import endodac_recipe.training.trainer as trainer

    calls = []
    measure = intrinsics.average_intrinsics

    def counted(*args, **kwargs):
        calls.append(1)
        return measure(*args, **kwargs)

    monkeypatch.setattr(trainer, "average_intrinsics", counted)
    monkeypatch.setattr(intrinsics, "average_intrinsics", counted)
    config = tiny_config(data, tmp_path / "run", max_steps=1, lighting=False, evaluate=True, export=True)
    written = train_evaluate_export(config, quiet=True)
    assert len(calls) == 1
    assert {"metrics", "export"} <= set(written)
    description = RunDescription.read(RunFolder(tmp_path / "run").description)
    info = json.loads((written["export"] / "endodac_export.json").read_text())
    assert info["adapters"]["default"]["intrinsics"] == list(description.intrinsics)
    assert info["input_size"] == [64, 96] and info["adapters"]["default"]["step"] == 1
    card = (written["export"] / "README.md").read_text()
    assert "## Training configuration" in card and "height: 64" in card and "## Metrics" in card


def test_the_summary_names_the_preset_and_a_resume_through_the_api_keeps_it(data: Path, tmp_path: Path) -> None:
    """``train_evaluate_export(config, preset=...)`` writes the preset into ``training_summary.json``; resumed without
    one (the API, not the CLI), the run keeps the name its summary has."""
    run = tmp_path / "run"
    train_evaluate_export(tiny_config(data, run, max_steps=1, lighting=False), quiet=True, preset="adapted")
    assert json.loads(RunFolder(run).summary.read_text())["preset"] == "adapted"
    train_evaluate_export(tiny_config(data, run, max_steps=2, lighting=False, resume=True), quiet=True)
    resumed = json.loads(RunFolder(run).summary.read_text())
    assert resumed["steps"] == 2 and resumed["preset"] == "adapted"
    # a fresh run through the API with no preset names none
    train_evaluate_export(tiny_config(data, tmp_path / "other", max_steps=1, lighting=False), quiet=True)
    assert "preset" not in json.loads(RunFolder(tmp_path / "other").summary.read_text())
