"""Feature extractors: documented grids, the real weight-loading paths, clear errors."""

from __future__ import annotations

import huggingface_hub.constants
import pytest
import torch
from transformers import Dinov2Config, Dinov2Model

from splatkit.features import available_extractors, get_extractor, resize_for_network


@pytest.fixture(scope="module")
def lite0():
    return get_extractor("efficientnet_lite0")


def test_registry():
    assert available_extractors()[0] == "efficientnet_lite0"
    assert {"dinov2_vitl14", "dinov2_vitb14", "dinov2_vits14"} <= set(available_extractors())
    with pytest.raises(ValueError, match="unknown feature extractor 'resnet'"):
        get_extractor("resnet")


def test_efficientnet_grid_and_pretrained_weights(lite0):
    images = torch.rand(2, 3, 135, 240)  # the authors' 1/8 iPhone frame, any aspect ratio
    f = lite0(images)
    assert f.shape == (2, 112, 33, 33) and f.dtype == torch.float32
    assert torch.isfinite(f).all()
    # the packaged ImageNet weights were loaded, not a fresh initialisation
    state = torch.load(lite0.weights, map_location="cpu", weights_only=True)
    assert torch.equal(lite0.model._conv_stem.weight, state["_conv_stem.weight"])
    assert torch.equal(lite0.model._blocks[10]._project_conv.weight, state["_blocks.10._project_conv.weight"])
    assert lite0.model is lite0.model  # loaded once, cached in the object
    # eval mode: a view's features do not depend on its batch mates
    assert torch.equal(lite0(images[:1]), f[:1])


def test_efficientnet_gives_the_bits_of_the_packaged_network_run_on_the_whole_batch(lite0):
    from efficientnet_lite_pytorch import EfficientNet
    from efficientnet_lite_pytorch.utils import get_model_params

    # The package's network as it ships (out-of-place ReLU6, zero-padded copies), the batch at once.
    blocks_args, global_params = get_model_params("efficientnet-lite0", {"image_size": lite0.input_size})
    packaged = EfficientNet(blocks_args, global_params)
    packaged.load_state_dict(torch.load(lite0.weights, map_location="cpu", weights_only=True))
    packaged.eval()
    images = torch.rand(3, 3, 68, 120)
    x = (resize_for_network(images, lite0.input_size) * 255.0 - 127.0) / 128.0
    with torch.inference_mode():
        expected = packaged._swish(packaged._bn0(packaged._conv_stem(x)))
        for blk in packaged._blocks[: lite0.block + 1]:
            expected = blk(expected)
    assert torch.equal(lite0(images), expected)


def test_efficientnet_missing_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="efficientnet-lite0-pytorch-model"):
        get_extractor("efficientnet_lite0", weights=tmp_path / "missing.pth")


def save_tiny_dinov2(folder, layers=12):
    torch.manual_seed(0)
    config = Dinov2Config(
        hidden_size=32, num_hidden_layers=layers, num_attention_heads=2, mlp_ratio=2, image_size=518
    )
    model = Dinov2Model(config).eval()
    model.save_pretrained(folder)
    return model


def test_dinov2_block11_tokens_through_weights_folder(tmp_path):
    reference = save_tiny_dinov2(tmp_path, layers=14)
    extractor = get_extractor("dinov2_vits14", weights=tmp_path)
    images = torch.rand(2, 3, 90, 160)
    f = extractor(images)
    assert f.shape == (2, 32, 37, 37)
    # independent of hidden_states indexing: hook the output of block 11 of the full model
    captured = {}
    reference.encoder.layer[11].register_forward_hook(lambda m, i, o: captured.update(out=o))
    x = torch.nn.functional.interpolate(
        images, (518, 518), mode="bilinear", align_corners=False, antialias=True
    )
    with torch.no_grad():
        reference(pixel_values=x)  # raw [0, 1] input: no ImageNet normalisation
    out = captured["out"][0] if isinstance(captured["out"], tuple) else captured["out"]
    patches = out[:, 1:]  # CLS dropped
    expected = patches.transpose(1, 2).reshape(2, 32, 37, 37)
    assert torch.allclose(f, expected, atol=1e-5)
    assert len(extractor.model.encoder.layer) == 12  # blocks after 11 are not run


def test_dinov2_too_shallow(tmp_path):
    save_tiny_dinov2(tmp_path, layers=11)
    with pytest.raises(ValueError, match="needs at least 12"):
        get_extractor("dinov2_vitb14", weights=tmp_path)(torch.rand(1, 3, 28, 28))


def test_dinov2_missing_weights(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="huggingface-cli download facebook/dinov2-large"):
        get_extractor("dinov2_vitl14", weights=tmp_path)  # no config.json
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    with pytest.raises(FileNotFoundError, match="not in the Hugging Face cache.*--weights DIR"):
        get_extractor("dinov2_vitl14")


def test_feature_size_of_the_config_sets_the_network_input():
    """DetectConfig.feature_size reaches the extractor: stride 16 gives a 14x14 grid at 224 (33x33 at 518)."""
    from splatkit.change import DetectConfig
    from splatkit.change.stages import config_extractor

    extractor = config_extractor(DetectConfig(feature_size=224))
    assert extractor.input_size == 224
    assert extractor(torch.rand(1, 3, 40, 60)).shape == (1, 112, 14, 14)
