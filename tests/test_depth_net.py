"""DepthNet: input handling, tapped blocks, output heads and their shapes, bad-input errors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from endodac_recipe.models import (
    DepthNet,
    DepthNetConfig,
    EncoderSpec,
    build_depth_net,
    default_layer_indices,
    dinov2_interpolate_pos_embed,
)

TINY = EncoderSpec("tiny", embed_dim=32, depth=6, num_heads=2, features=8, out_channels=(8, 16, 32, 32))


def _tiny(seed: int = 0, **config: object) -> DepthNet:
    torch.manual_seed(seed)
    net = build_depth_net(TINY, **config).eval()
    with torch.no_grad():  # timm's LayerScale init (1e-5) would make every block nearly the identity
        for name, p in net.named_parameters():
            if name.endswith(".gamma"):
                p.uniform_(0.5, 1.5)
    return net


def _copy_with(net: DepthNet, **config: object) -> DepthNet:
    """The same weights under another configuration."""
    other = DepthNet(net.config, **config).eval()
    other.load_state_dict(net.state_dict())
    return other


def test_multiscale_shapes_range_and_no_resize_at_the_reference_size() -> None:
    net = _tiny()
    images = torch.rand(2, 3, 256, 320)
    with torch.no_grad():
        out = net(images)  # multiscale is the default mode
        paths, feats = net.fusion_paths(images)
    assert feats.grid == (16, 20)  # run at 224 x 280 inside, like the reference
    assert [tuple(d.shape) for d in out.disparities] == [(2, 1, 256 // 2**s, 320 // 2**s) for s in range(4)]
    for d in out.disparities:
        assert d.min() > 0 and d.max() < 1
    # 256 x 320 is exactly what the decoders produce from a 16 x 20 grid, so nothing is resampled.
    decoders = [
        net.depth_head.conv_depth_1,
        net.depth_head.conv_depth_2,
        net.depth_head.conv_depth_3,
        net.depth_head.conv_depth_4,
    ]
    with torch.no_grad():
        for d, dec, p in zip(out.disparities, decoders, paths.finest_first()):
            assert torch.equal(d, torch.sigmoid(dec(p)))


def test_multiscale_returns_input_resolution_when_sizes_differ() -> None:
    net = _tiny()
    images = torch.rand(1, 3, 224, 280)
    with torch.no_grad():
        out = net(images, mode="multiscale")
        raw = net.depth_head.multiscale(net.fusion_paths(images)[0])
    assert [tuple(d.shape[-2:]) for d in out.disparities] == [(224, 280), (112, 140), (56, 70), (28, 35)]
    assert tuple(raw[0].shape[-2:]) == (256, 320)
    expected = F.interpolate(raw[1], size=(112, 140), mode="bilinear", align_corners=False)
    assert torch.allclose(out.disparities[1], expected)


def test_input_is_resized_to_the_vit_size_like_the_reference() -> None:
    net = _tiny(vit_size=(224, 280))
    native = _copy_with(net, vit_size=None)
    images = torch.rand(1, 3, 256, 320)
    resized = F.interpolate(images, size=(224, 280), mode="bilinear", align_corners=True)
    with torch.no_grad():
        a = net.forward_features(images)
        b = native.forward_features(resized)
        depth = net(images, mode="zero_shot").depth
        depth_native = native(resized, mode="zero_shot").depth
    assert a.input_size == (256, 320) and b.input_size == (224, 280)
    for x, y in zip(a.tokens, b.tokens):
        assert torch.equal(x, y)
    assert depth.shape == (1, 256, 320) and depth_native.shape == (1, 224, 280)
    back = F.interpolate(depth_native[:, None], size=(256, 320), mode="bilinear", align_corners=True)[:, 0]
    assert torch.allclose(depth, back)
    assert (depth >= 0).all()


def test_imagenet_normalisation_is_inside_the_model() -> None:
    net = _tiny(vit_size=None)
    raw = _copy_with(net, imagenet_normalize=False)
    images = torch.rand(1, 3, 56, 70)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        a = net.forward_features(images).tokens[-1]
        b = raw.forward_features((images - mean) / std).tokens[-1]
        c = raw.forward_features(images).tokens[-1]
    assert torch.allclose(a, b, atol=1e-5)
    assert not torch.allclose(a, c, atol=1e-2)
    assert "pixel_mean" not in net.state_dict()  # constants, not checkpoint entries


@pytest.mark.parametrize("layer_indices, taps", [(None, (2, 3, 4, 5)), ((0, 2, 4, 5), (0, 2, 4, 5))])
def test_head_is_fed_by_the_configured_blocks(layer_indices: tuple[int, ...] | None, taps: tuple[int, ...]) -> None:
    net = _tiny(vit_size=None, version="v1", layer_indices=layer_indices)
    assert net.layer_indices == taps
    images = torch.rand(1, 3, 70, 42)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    vit = net.pretrained
    with torch.no_grad():
        got = net.forward_features(images).tokens
        # Written out block by block, without timm's forward_intermediates.
        x = vit.patch_embed((images - mean) / std)  # (B, 5, 3, D)
        pos = dinov2_interpolate_pos_embed(vit.pos_embed, (5, 3))
        x = torch.cat([vit.cls_token, x.reshape(1, 15, -1)], dim=1) + pos
        expected = []
        for i, block in enumerate(vit.blocks):
            x = block(x)
            if i in taps:
                expected.append(vit.norm(x)[:, 1:])
    assert len(got) == 4
    for g, e in zip(got, expected):
        assert torch.allclose(g, e, atol=1e-6)


def test_default_layer_indices_follow_depth_anything() -> None:
    assert default_layer_indices(12, "v1") == (8, 9, 10, 11)
    assert default_layer_indices(24, "v1") == (20, 21, 22, 23)
    assert default_layer_indices(12, "v2") == (2, 5, 8, 11)
    assert default_layer_indices(24, "v2") == (4, 11, 17, 23)
    assert DepthNetConfig(encoder="vitl", version="v2").taps == (4, 11, 17, 23)
    with pytest.raises(ValueError, match="pass layer_indices"):
        default_layer_indices(6, "v2")


def test_pos_embed_interpolation_offset_and_identity() -> None:
    pos = torch.randn(1, 1 + 37 * 37, 8)
    assert dinov2_interpolate_pos_embed(pos, (37, 37)) is pos
    out = dinov2_interpolate_pos_embed(pos, (16, 20))
    assert out.shape == (1, 1 + 16 * 20, 8)
    assert torch.equal(out[:, 0], pos[:, 0])
    # The 0.1 offset changes the sampling positions compared with an explicit output size.
    grid = pos[:, 1:].reshape(1, 37, 37, 8).permute(0, 3, 1, 2)
    by_size = F.interpolate(grid, size=(16, 20), mode="bicubic", antialias=False)
    assert not torch.allclose(out[:, 1:], by_size.permute(0, 2, 3, 1).reshape(1, 320, 8), atol=1e-3)


def test_bad_inputs_get_clear_errors() -> None:
    net = _tiny(vit_size=None)
    with pytest.raises(ValueError, match=r"RGB images \(B, 3, H, W\).*got shape \(1, 4, 56, 56\)"):
        net(torch.rand(1, 4, 56, 56))
    with pytest.raises(ValueError, match="add a batch dimension"):
        net(torch.rand(3, 56, 56))
    with pytest.raises(TypeError, match="divide uint8 frames by 255"):
        net(torch.zeros(1, 3, 56, 56, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"input size 50x70 is not a multiple of the ViT patch size 14.*56x70"):
        net(torch.rand(1, 3, 50, 70))
    with pytest.raises(ValueError, match="mode must be"):
        net(torch.rand(1, 3, 56, 56), mode="depth")
    with pytest.raises(ValueError, match="multiples of 14"):
        DepthNetConfig(vit_size=(256, 320))
    with pytest.raises(ValueError, match="layer_indices must be 4 increasing"):
        DepthNetConfig(encoder=TINY, layer_indices=(0, 1, 2, 6))
    with pytest.raises(ValueError, match="unknown encoder"):
        DepthNetConfig(encoder="vitg")


def test_resize_option_accepts_any_size() -> None:
    net = _tiny(vit_size=None, resize_to_patch_multiple=True)
    images = torch.rand(1, 3, 50, 75)
    with torch.no_grad():
        feats = net.forward_features(images)
        out = net(images)
        depth = net(images, mode="zero_shot").depth
    assert feats.grid == (4, 5)  # 56 x 70
    assert [tuple(d.shape[-2:]) for d in out.disparities] == [(50, 75), (25, 37), (12, 18), (6, 9)]
    assert depth.shape == (1, 50, 75)


def test_inference_can_run_only_the_finest_decoder() -> None:
    net = _tiny()
    images = torch.rand(1, 3, 256, 320)
    with torch.no_grad():
        full = net(images)
        finest = net(images, scales=(0,))
        some = net(images, scales=(3, 1))
    assert finest.scales == (0,) and len(finest.disparities) == 1
    assert torch.equal(finest.at(0), full.disparities[0])
    assert torch.equal(some.at(1), full.at(1)) and torch.equal(some.disparities[0], full.disparities[3])
    with pytest.raises(KeyError, match="scale 2 was not computed"):
        some.at(2)
    with pytest.raises(ValueError, match="scales must be distinct"):
        net(images, scales=(0, 0))
    with pytest.raises(ValueError, match="scales must be distinct"):
        net(images, scales=(4,))
