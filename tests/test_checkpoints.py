"""load_depth_anything: parity with transformers' Depth Anything, official key layouts, strict errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import safetensors.torch
import torch
import torch.nn.functional as F

from endodac_recipe.models import (
    CheckpointMismatchError,
    EncoderSpec,
    build_depth_net,
    depth_anything_state_dict,
    load_depth_anything,
)

#: Key names and shapes of the released Depth Anything files (official .pth and transformers layouts).
KEYS_JSON = Path(__file__).parent / "data" / "depth_anything_keys.json"
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
# Tiny but complete layout: 12 blocks so that the v1 (8-11) and v2 (2, 5, 8, 11) taps differ.
TINY = dict(hidden=32, layers=12, heads=2, neck=[8, 16, 32, 32], fusion=8)


def _tiny_hf(out_indices: list[int], image: torch.Tensor, seed: int) -> torch.nn.Module:
    """A random transformers DepthAnythingForDepthEstimation, every tensor perturbed at its own scale.

    Default init would hide swapped biases / layer scales and leave the depth flat at the head's bias,
    so: weights get a fan-in scale, 1-D tensors (biases, norms, layer scales) random offsets, and the
    last bias is shifted so that 98 % of the pre-ReLU output is positive (the depth varies).
    """
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    backbone = Dinov2Config(
        hidden_size=TINY["hidden"],
        num_hidden_layers=TINY["layers"],
        num_attention_heads=TINY["heads"],
        image_size=518,
        patch_size=14,
        out_indices=out_indices,
        apply_layernorm=True,
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=TINY["hidden"],
        neck_hidden_sizes=TINY["neck"],
        fusion_hidden_size=TINY["fusion"],
        patch_size=14,
    )
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "embeddings" in name and p.ndim == 3:  # cls token, position embeddings
                p.normal_(0.0, 0.5)
            elif p.ndim >= 2:
                p.normal_(0.0, 1.5 / math.sqrt(p[0].numel()))
            else:
                p.add_(torch.randn_like(p) * 0.3 * p.abs().mean().clamp_min(0.1))
        pre: dict[str, torch.Tensor] = {}
        hook = model.head.conv3.register_forward_hook(lambda m, i, o: pre.setdefault("out", o))
        model(pixel_values=(image - MEAN) / STD)
        hook.remove()
        model.head.conv3.bias -= pre["out"].quantile(0.02)
    return model


@pytest.mark.parametrize("version, out_indices", [("v1", [9, 10, 11, 12]), ("v2", [3, 6, 9, 12])])
def test_zero_shot_matches_transformers_at_518(tmp_path: Path, version: str, out_indices: list[int]) -> None:
    image = torch.rand(1, 3, 518, 518, generator=torch.Generator().manual_seed(1))
    hf = _tiny_hf(out_indices, image, seed=len(version) + out_indices[0])
    hf.save_pretrained(tmp_path / "hf")
    with torch.no_grad():
        expected = hf(pixel_values=(image - MEAN) / STD).predicted_depth
    assert expected.std() > 0.05 * expected.abs().max(), "the reference depth must vary for a real comparison"

    net = load_depth_anything(tmp_path / "hf", vit_size=None).eval()
    assert net.config.version == version
    assert net.layer_indices == tuple(i - 1 for i in out_indices)
    with torch.no_grad():
        depth = net(image, mode="zero_shot").depth
    assert depth.shape == (1, 518, 518)
    assert (depth - expected).abs().max() <= 2e-5 * expected.abs().max()

    # Sensitivity: the same weights tapped at the other version's blocks give a clearly different depth.
    cfg_path = tmp_path / "hf" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    other = [9, 10, 11, 12] if version == "v2" else [3, 6, 9, 12]
    cfg["backbone_config"]["out_indices"] = other
    cfg["backbone_config"]["out_features"] = [f"stage{i}" for i in other]
    cfg_path.write_text(json.dumps(cfg))
    with torch.no_grad():
        wrong = load_depth_anything(tmp_path / "hf", vit_size=None).eval()(image, mode="zero_shot").depth
    assert (wrong - expected).abs().max() > 100 * 2e-5 * expected.abs().max()


def _dinov2_pos_embed_restated(pos_embed: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """DINOv2's ``interpolate_pos_encoding`` (vision_transformer.py:179-210), written out again for the test."""
    n_patch_pos = pos_embed.shape[1] - 1
    w0, h0 = height // 14, width // 14  # DINOv2 calls the first image axis "w"
    if w0 * h0 == n_patch_pos and height == width:
        return pos_embed
    side = int(math.sqrt(n_patch_pos))
    grid = pos_embed[:, 1:].float().reshape(1, side, side, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, scale_factor=((w0 + 0.1) / side, (h0 + 0.1) / side), mode="bicubic", antialias=False)
    grid = grid.permute(0, 2, 3, 1).reshape(1, w0 * h0, -1)
    return torch.cat([pos_embed[:, :1].float(), grid], dim=1).to(pos_embed.dtype)


def test_non_square_features_use_dinov2_interpolation(tmp_path: Path) -> None:
    image = torch.rand(2, 3, 224, 280, generator=torch.Generator().manual_seed(2))
    hf = _tiny_hf([3, 6, 9, 12], torch.rand(1, 3, 518, 518), seed=5)
    hf.save_pretrained(tmp_path / "hf")
    net = load_depth_anything(tmp_path / "hf", vit_size=None).eval()
    emb = hf.backbone.embeddings

    def features() -> list[torch.Tensor]:
        with torch.no_grad():
            maps = hf.backbone(pixel_values=(image - MEAN) / STD).feature_maps
        return [m[:, 1:] for m in maps]

    transformers_own = features()
    emb.interpolate_pos_encoding = lambda x, h, w: _dinov2_pos_embed_restated(emb.position_embeddings, h, w)
    reference = features()
    with torch.no_grad():
        ours = net.forward_features(image)
    assert ours.grid == (16, 20)
    for mine, ref, hf_own in zip(ours.tokens, reference, transformers_own):
        assert mine.shape == ref.shape == (2, 16 * 20, TINY["hidden"])
        assert (mine - ref).abs().max() < 1e-4
        # transformers' own interpolation (no offset) is measurably different here: the test can fail.
        assert (hf_own - ref).abs().max() > 1e-2


def test_transformers_v5_attention_names_load(tmp_path: Path) -> None:
    image = torch.rand(1, 3, 518, 518, generator=torch.Generator().manual_seed(3))
    hf = _tiny_hf([9, 10, 11, 12], image, seed=7)
    hf.save_pretrained(tmp_path / "legacy")
    legacy = safetensors.torch.load_file(str(tmp_path / "legacy" / "model.safetensors"))
    renames = {
        "attention.attention.query.": "attention.q_proj.",
        "attention.attention.key.": "attention.k_proj.",
        "attention.attention.value.": "attention.v_proj.",
        "attention.output.dense.": "attention.o_proj.",
    }
    v5 = {}
    for key, value in legacy.items():
        for old, new in renames.items():
            key = key.replace(old, new)
        v5[key] = value
    assert any(".q_proj." in k for k in v5)
    (tmp_path / "v5").mkdir()
    safetensors.torch.save_file(v5, str(tmp_path / "v5" / "model.safetensors"))
    (tmp_path / "v5" / "config.json").write_text((tmp_path / "legacy" / "config.json").read_text())
    a = load_depth_anything(tmp_path / "legacy", vit_size=None).state_dict()
    b = load_depth_anything(tmp_path / "v5", vit_size=None).state_dict()
    for key in a:
        if "conv_depth_" not in key:  # the new decoders are random in each
            assert torch.equal(a[key], b[key]), key


def test_hf_missing_key_is_named_in_hf_terms(tmp_path: Path) -> None:
    hf = _tiny_hf([9, 10, 11, 12], torch.rand(1, 3, 518, 518), seed=9)
    hf.save_pretrained(tmp_path / "hf")
    weights = tmp_path / "hf" / "model.safetensors"
    sd = safetensors.torch.load_file(str(weights))
    gone = "backbone.encoder.layer.4.attention.attention.key.bias"
    del sd[gone]
    sd["neck.extra.weight"] = torch.zeros(1)
    safetensors.torch.save_file(sd, str(weights))
    with pytest.raises(CheckpointMismatchError, match="1 missing") as err:
        load_depth_anything(tmp_path / "hf")
    assert gone in str(err.value) and "neck.extra.weight" in str(err.value)
    assert err.value.missing == [gone] and err.value.unexpected == ["neck.extra.weight"]

    cfg_path = tmp_path / "hf" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["depth_estimation_type"] = "metric"
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="depth_estimation_type='metric'"):
        load_depth_anything(tmp_path / "hf")


# --------------------------------------------------------------------------- official layouts


def _official_state_dict(size: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with the official Depth Anything key names and shapes (``tests/data`` key table)."""
    layout = json.loads(KEYS_JSON.read_text())[size]["official"]
    gen = torch.Generator().manual_seed(seed)
    return {key: torch.randn(shape, generator=gen) * 0.02 for key, shape in layout}


SIZES = [
    pytest.param("vits", 384, 12, id="vits"),
    pytest.param("vitb", 768, 12, id="vitb"),
    pytest.param("vitl", 1024, 24, id="vitl", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("size, dim, depth", SIZES)
def test_official_layout_loads_strictly(tmp_path: Path, size: str, dim: int, depth: int) -> None:
    sd = _official_state_dict(size)
    assert len(sd) == 7 + 14 * depth + 64
    torch.save(sd, tmp_path / "depth_anything.pth")
    version = "v2" if size == "vits" else "v1"
    net = load_depth_anything(tmp_path / "depth_anything.pth", version=version)
    assert net.config.spec.name == size and net.config.spec.embed_dim == dim
    expected_taps = {"vits": (2, 5, 8, 11), "vitb": (8, 9, 10, 11), "vitl": (20, 21, 22, 23)}[size]
    assert net.layer_indices == expected_taps
    loaded = net.state_dict()
    for key, value in sd.items():
        if key != "pretrained.mask_token":
            assert torch.equal(loaded[key], value), key
    assert {k for k in loaded if not k.startswith("depth_head.conv_depth_")} == set(sd) - {"pretrained.mask_token"}


@pytest.mark.parametrize("size", ["vits", "vitb", "vitl"])
def test_key_tables_of_every_released_size(size: str) -> None:
    """DepthNet's keys are the official ones; the HF mapping covers the on-disk and v5 tables exactly."""
    from endodac_recipe.models.depth_anything_weights import _hf_source

    tables = json.loads(KEYS_JSON.read_text())[size]
    with torch.device("meta"):  # shapes only: no memory, no init time
        net = build_depth_net(size)
    official = {k: list(s) for k, s in tables["official"]}
    model = {k: list(v.shape) for k, v in net.state_dict().items() if not k.startswith("depth_head.conv_depth_")}
    assert model == {k: s for k, s in official.items() if k != "pretrained.mask_token"}
    for layout, v5_names in (("hf_disk", False), ("hf_in_memory_v5", True)):
        hf = {k: list(s) for k, s in tables[layout]}
        used: list[str] = []
        for key, shape in official.items():
            sources, _ = _hf_source(key, v5_names)
            used.extend(sources)
            rows = sum(hf[src][0] for src in sources)
            assert [rows, *hf[sources[0]][1:]] == shape, (layout, key, sources)
        assert sorted(used) == sorted(hf), layout


def test_official_layout_removed_or_renamed_key_fails(tmp_path: Path) -> None:
    sd = _official_state_dict("vits")
    removed = dict(sd)
    del removed["pretrained.blocks.7.ls2.gamma"]
    torch.save(removed, tmp_path / "removed.pth")
    with pytest.raises(CheckpointMismatchError, match=r"1 missing key\(s\): pretrained\.blocks\.7\.ls2\.gamma"):
        load_depth_anything(tmp_path / "removed.pth", version="v1")

    renamed = dict(sd)
    renamed["depth_head.scratch.refinenet2.resConfUnit1.conv9.bias"] = renamed.pop(
        "depth_head.scratch.refinenet2.resConfUnit1.conv1.bias"
    )
    torch.save(renamed, tmp_path / "renamed.pth")
    with pytest.raises(CheckpointMismatchError) as err:
        load_depth_anything(tmp_path / "renamed.pth", version="v1")
    assert err.value.missing == ["depth_head.scratch.refinenet2.resConfUnit1.conv1.bias"]
    assert err.value.unexpected == ["depth_head.scratch.refinenet2.resConfUnit1.conv9.bias"]
    assert "conv9" in str(err.value)

    reshaped = dict(sd)
    reshaped["depth_head.projects.2.bias"] = torch.zeros(7)
    torch.save(reshaped, tmp_path / "reshaped.pth")
    with pytest.raises(CheckpointMismatchError, match=r"depth_head\.projects\.2\.bias \(file \[7\], model \[192\]\)"):
        load_depth_anything(tmp_path / "reshaped.pth", version="v1")


# --------------------------------------------------------------------------- round trips and errors

SPEC = EncoderSpec("tiny", embed_dim=32, depth=6, num_heads=2, features=8, out_channels=(8, 16, 32, 32))


def test_official_round_trip_pth_and_mixin_folder(tmp_path: Path) -> None:
    net = build_depth_net(SPEC, layer_indices=(1, 3, 4, 5), vit_size=None).eval()
    sd = depth_anything_state_dict(net)
    assert set(sd) - set(net.state_dict()) == {"pretrained.mask_token"}
    torch.save(sd, tmp_path / "w.pth")
    x = torch.rand(1, 3, 70, 98)
    loaded = load_depth_anything(tmp_path / "w.pth", layer_indices=(1, 3, 4, 5), num_heads=2, vit_size=None).eval()
    with torch.no_grad():
        assert torch.equal(loaded(x, mode="zero_shot").depth, net(x, mode="zero_shot").depth)

    # v1 mixin save: config.json + model.safetensors with the official keys; v1 is implied.
    mixin = tmp_path / "mixin"
    mixin.mkdir()
    v1_net = build_depth_net(SPEC, version="v1", vit_size=None).eval()
    safetensors.torch.save_file(depth_anything_state_dict(v1_net), str(mixin / "model.safetensors"))
    (mixin / "config.json").write_text(json.dumps({"encoder": "tiny", "features": 8, "out_channels": [8, 16, 32, 32]}))
    from_mixin = load_depth_anything(mixin, num_heads=2, vit_size=None).eval()
    assert from_mixin.config.version == "v1" and from_mixin.layer_indices == (2, 3, 4, 5)
    with torch.no_grad():
        assert torch.equal(from_mixin(x, mode="zero_shot").depth, v1_net(x, mode="zero_shot").depth)


def test_decoders_load_only_when_all_present(tmp_path: Path) -> None:
    net = build_depth_net(SPEC, vit_size=None)
    full = depth_anything_state_dict(net, include_decoders=True)
    torch.save(full, tmp_path / "full.pth")
    loaded = load_depth_anything(tmp_path / "full.pth", version="v1", num_heads=2)
    for key, value in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    partial = {k: v for k, v in full.items() if not k.startswith("depth_head.conv_depth_4.")}
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(CheckpointMismatchError, match="conv_depth_4"):
        load_depth_anything(tmp_path / "partial.pth", version="v1", num_heads=2)


def test_loader_errors_name_the_fix(tmp_path: Path) -> None:
    sd = depth_anything_state_dict(build_depth_net(SPEC))
    torch.save(sd, tmp_path / "w.pth")
    with pytest.raises(ValueError, match="pass version='v1'"):
        load_depth_anything(tmp_path / "w.pth")
    torch.save({"model": sd}, tmp_path / "wrapped.pth")
    with pytest.raises(ValueError, match=r"wraps its weights in \{'model'"):
        load_depth_anything(tmp_path / "wrapped.pth", version="v1")
    torch.save({"module." + k: v for k, v in sd.items()}, tmp_path / "ddp.pth")
    with pytest.raises(ValueError, match="strip that prefix"):
        load_depth_anything(tmp_path / "ddp.pth", version="v1")
    with pytest.raises(FileNotFoundError):
        load_depth_anything(tmp_path / "absent.pth", version="v1")
    with pytest.raises(TypeError, match="infers"):
        load_depth_anything(tmp_path / "w.pth", version="v1", encoder="vitb")


def test_a_write_without_room_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch) -> None:
    import errno

    from endodac_recipe import atomic_files
    from endodac_recipe.atomic_files import WriteFailedError, save_checkpoint, save_safetensors, write_text_atomic

    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 1})
    old = path.read_bytes()
    torch_failure = RuntimeError(
        "[enforce fail at inline_container.cc:664] . unexpected pos 64 vs 0\n"
        "PytorchStreamWriter failed writing file data/0: file write failed"
    )
    for failure, cause in (
        (torch_failure, "PytorchStreamWriter failed"),
        (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
    ):

        def fail(*args, failure=failure, **kwargs):
            raise failure

        monkeypatch.setattr(torch, "save", fail)
        with pytest.raises(WriteFailedError, match=f"could not write {path}: .*{cause}") as caught:
            save_checkpoint(path, {"step": 2})
        assert caught.value.path == path and isinstance(caught.value, OSError)
        assert path.read_bytes() == old and not list(tmp_path.glob(".*.tmp"))
    monkeypatch.undo()

    # safetensors reports the Rust io error in its message: the same error
    def rust_failure(*args, **kwargs):
        raise safetensors.SafetensorError(
            'Error while serializing: IoError(Os { code: 27, kind: FileTooLarge, message: "File too large" })'
        )

    monkeypatch.setattr(safetensors.torch, "save_file", rust_failure)
    with pytest.raises(WriteFailedError, match="could not write .*a.safetensors: .*File too large"):
        save_safetensors(tmp_path / "a.safetensors", {"x": torch.zeros(2)})
    assert not (tmp_path / "a.safetensors").exists()
    # other failures are not disguised as a full disk
    monkeypatch.setattr(atomic_files.Path, "write_text", lambda *a, **k: (_ for _ in ()).throw(TypeError("bad")))
    with pytest.raises(TypeError, match="bad"):
        write_text_atomic(tmp_path / "a.json", "{}")
    assert not (tmp_path / "a.json").exists() and not list(tmp_path.glob(".*.tmp"))
