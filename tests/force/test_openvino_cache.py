"""The OpenVINO backend keeps its converted FEATS graph in the cache and reads it back in a later start."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import openvino
import pytest
import torch

from farm_core.force.network import FeatsUNet
from farm_core.force.openvino_runner import OpenVinoRunner, conversion_key


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FARM_CACHE_DIR", str(tmp_path))
    return tmp_path / "openvino"


def _model(seed: int) -> FeatsUNet:
    torch.manual_seed(seed)
    return FeatsUNet().eval()


def test_a_second_start_reads_the_converted_graph(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = _model(0)
    crops = np.random.default_rng(0).integers(0, 256, (1, 240, 320, 3), dtype=np.uint8)
    first = OpenVinoRunner(model, threads=1)
    assert first.source == "converted" and len(list(cache.glob("feats-*.xml"))) == 1
    assert not list(cache.glob("*.tmp*"))  # written under temporary names, then renamed

    def no_conversion(*args: object, **kwargs: object) -> None:
        raise AssertionError("converted again although the cache holds the graph")

    monkeypatch.setattr(openvino, "convert_model", no_conversion)
    second = OpenVinoRunner(model, threads=1)
    assert second.source == "cache"
    # fp32 weights kept as they are: the same numbers as the graph converted in this process
    np.testing.assert_array_equal(second.infer_u8(crops), first.infer_u8(crops))


def test_other_weights_get_their_own_entry_and_a_damaged_one_is_replaced(cache: Path) -> None:
    a, b = _model(0), _model(1)
    assert conversion_key(a, "v") != conversion_key(b, "v")
    assert conversion_key(a, "v") == conversion_key(_model(0), "v")
    assert conversion_key(a, "v") != conversion_key(a, "w")  # another OpenVINO converts anew
    OpenVinoRunner(a, threads=1)
    entry = next(cache.glob("feats-*.xml"))
    entry.write_text("not an IR file")
    again = OpenVinoRunner(a, threads=1)
    assert again.source == "converted" and entry.read_text().startswith("<?xml")
    assert OpenVinoRunner(a, threads=1).source == "cache"


def test_cache_off_always_converts(cache: Path) -> None:
    model = _model(0)
    OpenVinoRunner(model, threads=1)
    assert OpenVinoRunner(model, threads=1, cache=False).source == "converted"
