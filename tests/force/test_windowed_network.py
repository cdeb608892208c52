"""The windowed FEATS network: the full network's outputs and gradients on cell-aligned inputs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
from farm_core.force.network import FeatsUNet
from farm_core.force.normalization import ForceNormalization
from farm_core.force.preprocess import CELL_ALIGNED_BACKGROUND_U8, CellAlignedHighPass, to_input_tensor
from farm_core.force.windowed import Region, WindowedFeatsUNet
from sim.tactile.dataset import TactileDataGenerator

BACKGROUND = CELL_ALIGNED_BACKGROUND_U8 / 255.0


def _staged_inputs(gelsight_fixtures: Path, n_sim: int = 3) -> torch.Tensor:
    stage = CellAlignedHighPass()
    frames = [np.ascontiguousarray(cv2.imread(str(gelsight_fixtures / "cuboid_10-2-284.png"))[..., ::-1])]
    gen = TactileDataGenerator(seed=21)
    frames += [gen.sample().image for _ in range(n_sim)]
    return to_input_tensor([stage(f) for f in frames])


def test_stage_output_is_background_outside_its_content_region(gelsight_fixtures: Path) -> None:
    x = _staged_inputs(gelsight_fixtures, n_sim=1)
    r = CellAlignedHighPass().content_region
    outside = torch.ones_like(x, dtype=torch.bool)
    outside[..., r.r0 : r.r1, r.c0 : r.c1] = False
    assert torch.all(x[outside] == BACKGROUND)
    assert (x[..., r.r0 : r.r1, r.c0 : r.c1] != BACKGROUND).any()  # the press is in there


def test_encoder_maps_are_constant_outside_the_planned_windows() -> None:
    """The plan's windows hold everything that differs from the background's propagated constant."""
    torch.manual_seed(0)
    model = FeatsUNet().eval()
    region = Region(94, 146, 94, 226)
    x = torch.full((1, 3, 240, 320), BACKGROUND)
    x[..., region.r0 : region.r1, region.c0 : region.c1] = torch.rand(1, 3, *region.shape)
    windowed = WindowedFeatsUNet(model, region, BACKGROUND)
    with torch.no_grad():
        feats = model.encoder(x)
    for f, (win, hw) in zip(feats, windowed.encoder_windows(), strict=True):
        assert tuple(f.shape[-2:]) == hw
        outside = torch.ones(hw, dtype=torch.bool)
        outside[win.r0 : win.r1, win.c0 : win.c1] = False
        if outside.any():
            rest = f[0][:, outside]  # C x pixels outside the window: one value per channel
            assert torch.allclose(rest, rest[:, :1].expand_as(rest), atol=1e-6)
            # and the window is not larger than needed: its border rows differ from the constant
            assert not torch.allclose(f[0, :, win.r0, win.c0 : win.c1], rest[:, :1].expand(-1, win.c1 - win.c0))
    assert windowed.encoder_windows()[0][0] == Region(90, 146, 90, 226)  # two 3x3 convs: 2 pixels each side


def test_windowed_equals_the_full_network_on_stage_outputs(gelsight_fixtures: Path) -> None:
    est = ForceEstimator.load(SIM_WEIGHTS, backend="eager", windowed=False)
    x = _staged_inputs(gelsight_fixtures)
    windowed = WindowedFeatsUNet(est.model, CellAlignedHighPass().content_region, BACKGROUND).eval()
    with torch.no_grad():
        full, win = est.model(x), windowed(x)
    assert win.shape == full.shape == (4, 3, 24, 32)
    assert float((win - full).abs().max()) <= 1e-5 * float(full.abs().max())


def test_windowed_gradients_equal_the_full_networks(gelsight_fixtures: Path) -> None:
    """Training on the windowed network trains the FEATS parameters exactly as the full network would."""
    torch.manual_seed(1)
    model = FeatsUNet().train()
    x = _staged_inputs(gelsight_fixtures, n_sim=1)
    target = torch.rand(x.shape[0], 3, 24, 32)
    grads = []
    for net in (model, WindowedFeatsUNet(model, CellAlignedHighPass().content_region, BACKGROUND)):
        model.zero_grad()
        torch.mean((net(x) - target) ** 2).backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    assert grads[0].numel() == sum(p.numel() for p in model.parameters())
    assert float(torch.linalg.vector_norm(grads[1] - grads[0])) <= 1e-4 * float(torch.linalg.vector_norm(grads[0]))


def test_estimator_runs_windowed_only_behind_the_cell_aligned_stage(gelsight_fixtures: Path) -> None:
    sim = ForceEstimator.load(SIM_WEIGHTS, backend="eager")
    assert isinstance(sim.input_transform, CellAlignedHighPass) and isinstance(sim.net, WindowedFeatsUNet)
    assert ForceEstimator.load(SIM_WEIGHTS, backend="eager", windowed=False).net is not sim.net
    norm = ForceNormalization((-1.0, -1.0, -1.0), (1.0, 1.0, 0.0))
    feats = ForceEstimator(FeatsUNet(), norm, backend="eager")  # FEATS reference weights: raw crops
    assert feats.net is feats.model
    frame = np.ascontiguousarray(cv2.imread(str(gelsight_fixtures / "cuboid_10-2-284.png"))[..., ::-1])
    full = ForceEstimator.load(SIM_WEIGHTS, backend="eager", windowed=False).estimate(frame)
    for backend in ("eager", "openvino"):
        got = ForceEstimator.load(SIM_WEIGHTS, backend=backend).estimate(frame)
        assert np.abs(got.grid_n - full.grid_n).max() <= 1e-4 * np.abs(full.grid_n).max()
