"""Where the lab's FEATS estimator runs: ``FARM_FEATS_DEVICE`` (auto: CUDA when present), checked before
anything is built."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from app.config import Settings
from farm_core.errors import ConfigurationError
from farm_core.force import estimator as estimator_module
from farm_core.force.estimator import FEATS_DEVICE_ENV, SIM_WEIGHTS, feats_device, shared_estimator

HAS_CUDA = torch.cuda.is_available()


def test_auto_is_cuda_when_present_else_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    expected = torch.device("cuda" if HAS_CUDA else "cpu")
    monkeypatch.delenv(FEATS_DEVICE_ENV, raising=False)
    assert feats_device() == expected and feats_device("auto") == expected and feats_device(" AUTO ") == expected
    monkeypatch.setenv(FEATS_DEVICE_ENV, "cpu")
    assert feats_device() == torch.device("cpu")  # the variable when no choice is given
    assert feats_device("auto") == expected  # an explicit choice wins over it


@pytest.mark.parametrize("name", ["tpu", "banana", "meta", "cuda:x"])
def test_a_name_that_is_no_feats_device_is_refused_with_the_choices(name: str) -> None:
    with pytest.raises(ConfigurationError, match=r"auto, cpu, cuda|cpu or cuda") as err:
        feats_device(name)
    assert name in str(err.value) and FEATS_DEVICE_ENV in str(err.value)


def test_cuda_that_torch_does_not_see_is_refused() -> None:
    missing = f"cuda:{torch.cuda.device_count()}" if HAS_CUDA else "cuda"
    with pytest.raises(ConfigurationError, match="CUDA GPU"):
        feats_device(missing)


def test_the_shared_estimator_is_one_per_device_and_a_bad_device_builds_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(FEATS_DEVICE_ENV, raising=False)
    est = shared_estimator(SIM_WEIGHTS)
    assert est.device == feats_device()
    assert shared_estimator(SIM_WEIGHTS, device=str(feats_device())) is est  # the same device: the same one
    prov = est.provenance()
    assert prov["device"] == est.device.type and prov["backend"] == est.backend
    before = dict(estimator_module._SHARED)
    monkeypatch.setenv(FEATS_DEVICE_ENV, "tpu")
    with pytest.raises(ConfigurationError, match="tpu"):
        shared_estimator(SIM_WEIGHTS)
    assert before == estimator_module._SHARED  # nothing built, nothing replaced


def test_the_server_setting_takes_only_device_names(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(FEATS_DEVICE_ENV, "cuda:1")
    assert Settings().feats_device == "cuda:1"  # checked against the GPUs when the estimator is built
    monkeypatch.setenv(FEATS_DEVICE_ENV, "gpu")
    with pytest.raises(ValidationError, match="feats_device"):
        Settings()


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA GPU")
def test_on_cuda_the_estimates_stay_within_one_percent_of_the_cpu() -> None:
    from sim.tactile.dataset import TactileDataGenerator

    gen = TactileDataGenerator(seed=77)
    frames = [gen.sample().image for _ in range(4)]
    cpu = shared_estimator(SIM_WEIGHTS, device="cpu").estimate_batch(frames)
    gpu = shared_estimator(SIM_WEIGHTS, device="cuda").estimate_batch(frames)
    for c, g in zip(cpu, gpu, strict=True):
        scale = max(1e-6, float(abs(c.grid_n).max()))
        assert float(abs(g.grid_n - c.grid_n).max()) <= 0.01 * scale
