"""The FEATS network: parameter count, state-dict layout, strict loading, crop rounding, bad checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torchvision

from farm_core.errors import DataError
from farm_core.force.estimator import ForceEstimator, load_state_dict
from farm_core.force.network import FEATS_PARAMETER_COUNT, FeatsUNet, center_crop, parameter_count


def test_parameter_count_is_feats() -> None:
    assert parameter_count(FeatsUNet()) == FEATS_PARAMETER_COUNT == 1_941_139


def test_state_dict_key_layout_is_the_feats_reference() -> None:
    keys = set(FeatsUNet().state_dict())
    expected = set()
    for i in range(5):
        for conv in ("conv1", "conv2"):
            expected |= {f"encoder.enc_blocks.{i}.{conv}.weight", f"encoder.enc_blocks.{i}.{conv}.bias"}
    for i in range(4):
        expected |= {f"decoder.upconvs.{i}.weight", f"decoder.upconvs.{i}.bias"}
        for conv in ("conv1", "conv2"):
            expected |= {f"decoder.dec_blocks.{i}.{conv}.weight", f"decoder.dec_blocks.{i}.{conv}.bias"}
    expected |= {"head.weight", "head.bias"}
    assert keys == expected
    sd = FeatsUNet().state_dict()
    assert tuple(sd["encoder.enc_blocks.0.conv1.weight"].shape) == (16, 3, 3, 3)
    assert tuple(sd["decoder.upconvs.0.weight"].shape) == (256, 128, 2, 2)
    assert tuple(sd["head.weight"].shape) == (3, 16, 1, 1)


def test_output_shape_and_nearest_resize() -> None:
    torch.manual_seed(0)
    out = FeatsUNet()(torch.rand(2, 3, 240, 320))
    assert out.shape == (2, 3, 24, 32)


@pytest.mark.parametrize(("H", "W", "h", "w"), [(53, 73, 20, 40), (22, 32, 14, 24), (236, 316, 56, 136), (9, 8, 4, 3)])
def test_center_crop_rounds_like_torchvision(H: int, W: int, h: int, w: int) -> None:
    x = torch.arange(H * W, dtype=torch.float32).reshape(1, 1, H, W)
    assert torch.equal(center_crop(x, h, w), torchvision.transforms.CenterCrop([h, w])(x))


def test_feats_pt_state_dict_loads_strict(tmp_path: Path, gelsight_fixtures: Path) -> None:
    torch.manual_seed(1)
    model = FeatsUNet()
    pt = tmp_path / "feats_unet.pt"
    torch.save(model.state_dict(), pt)  # what the FEATS reference code writes
    est = ForceEstimator.load(pt, gelsight_fixtures / "normalization_08042025_122519.npy", backend="eager")
    x = torch.rand(1, 3, 240, 320)
    with torch.no_grad():
        assert torch.allclose(est.model(x), model.eval()(x), atol=1e-6)


def test_wrong_layout_fails_with_expected_layout(tmp_path: Path) -> None:
    sd = FeatsUNet().state_dict()
    sd["encoder.blocks.0.weight"] = sd.pop("encoder.enc_blocks.0.conv1.weight")
    pt = tmp_path / "bad.pt"
    torch.save(sd, pt)
    with pytest.raises(DataError, match=r"missing keys.*encoder\.enc_blocks\.0\.conv1\.weight.*expected the FEATS"):
        load_state_dict(pt)
    wide = FeatsUNet(enc_chs=(3, 64, 128, 256, 512, 1024), dec_chs=(1024, 512, 256, 128, 64)).state_dict()
    torch.save(wide, pt)
    with pytest.raises(DataError, match="wrong shapes"):
        load_state_dict(pt)


def test_pt_without_norm_is_refused(tmp_path: Path) -> None:
    pt = tmp_path / "m.pth"
    torch.save(FeatsUNet().state_dict(), pt)
    with pytest.raises(DataError, match="no normalisation"):
        ForceEstimator.load(pt)
