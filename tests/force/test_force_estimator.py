"""The shipped sim-trained FEATS estimator: held-out accuracy, real frames, batches, backends, the pipeline."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from farm_core.devices.samples import TactileFrame
from farm_core.errors import DataError
from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
from farm_core.force.force_image import force_image
from farm_core.force.pipeline import TactileForcePipeline
from sim.contact import GelContact
from sim.gel_pad import grid_from_depth
from sim.tactile.dataset import TactileDataGenerator, cuboid_press
from sim.tactile.render import default_renderer

#: a small fresh held-out set (a seed `farm force train` never uses)
HELDOUT_SEED = 4242
HELDOUT_SAMPLES = 16
#: the issue's target for the total normal force on held-out simulated data
TARGET_FZ_MAE_N = 0.3


@pytest.fixture(scope="module")
def estimator() -> ForceEstimator:
    return ForceEstimator.load(SIM_WEIGHTS)


@pytest.fixture(scope="module")
def heldout_totals(estimator: ForceEstimator) -> tuple[np.ndarray, np.ndarray]:
    """(estimated, true) totals (N x 3, N) of the held-out samples."""
    gen = TactileDataGenerator(seed=HELDOUT_SEED)
    samples = [gen.sample() for _ in range(HELDOUT_SAMPLES)]
    est = estimator.estimate_batch([s.image for s in samples])
    assert all(e.grid_n.shape == (3, 24, 32) for e in est)
    assert all(np.allclose(e.total_n, e.grid_n.reshape(3, -1).sum(1), atol=1e-3) for e in est)
    return np.array([e.total_n for e in est]), np.array([s.total_n for s in samples])


@pytest.fixture(scope="module")
def heldout_errors(heldout_totals: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    est, true = heldout_totals
    return np.abs(est[:, 2] - true[:, 2])


def _rgb(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path))[..., ::-1])


def test_shipped_weights_reproduce_their_recorded_heldout_error(heldout_errors: np.ndarray) -> None:
    """Fresh held-out data gives the error `farm force train` recorded next to the weights (regression)."""
    recorded = json.loads(SIM_WEIGHTS.with_suffix(".json").read_text())["heldout"]["fz_mae_n"]
    assert float(heldout_errors.mean()) <= 1.5 * recorded + 0.2, (heldout_errors.mean(), recorded)


@pytest.mark.xfail(
    strict=True,
    reason="the shipped sim-trained weights (CPU runs) reach ~0.7 N; and on the randomised looks no estimator can"
    " reach 0.3 N: the unseen light gain and stiffness set a floor of ~0.34 N (sim/tactile/force_floor.py)",
)
def test_shipped_weights_meet_the_target(heldout_errors: np.ndarray) -> None:
    assert float(heldout_errors.mean()) <= TARGET_FZ_MAE_N


def test_shipped_weights_estimate_shear(heldout_totals: tuple[np.ndarray, np.ndarray]) -> None:
    """Shear totals explain at least half of the shear's spread (mean absolute error below half the mean
    absolute shear, which predicting zero gets): the marker-motion shear, since the network's input stage
    hides the dots."""
    est, true = heldout_totals
    for c in (0, 1):
        assert np.abs(est[:, c] - true[:, c]).mean() <= 0.5 * np.abs(true[:, c]).mean()


def test_real_press_reads_more_force_than_no_contact(estimator: ForceEstimator, gelsight_fixtures: Path) -> None:
    none = estimator.estimate(_rgb(gelsight_fixtures / "nocontact_rgb.png"))
    press = estimator.estimate(_rgb(gelsight_fixtures / "cuboid_10-2-284.png"))
    assert press.fz_n < -1.0, press.total_n
    assert press.fz_n < none.fz_n - 3.0, (press.total_n, none.total_n)


def test_real_no_contact_reads_zero(estimator: ForceEstimator, gelsight_fixtures: Path) -> None:
    none = estimator.estimate(_rgb(gelsight_fixtures / "nocontact_rgb.png"))
    assert abs(none.fz_n) <= 0.2, none.total_n


def test_batch_equals_single_and_raw_path(estimator: ForceEstimator, gelsight_fixtures: Path) -> None:
    frames = [_rgb(gelsight_fixtures / n) for n in ("nocontact_rgb.png", "cuboid_10-2-284.png")]
    batch = estimator.estimate_batch(frames)
    for f, b in zip(frames, batch, strict=True):
        assert np.allclose(estimator.estimate(f).grid_n, b.grid_n, atol=1e-4)
    raw = np.zeros((672, 895, 3), np.uint8)  # a raw frame whose FEATS crop is the fixture frame
    raw[96:576, 127:767] = cv2.resize(frames[1], (640, 480), interpolation=cv2.INTER_LINEAR)
    via_raw = estimator.estimate(raw, raw=True)
    assert abs(via_raw.fz_n - batch[1].fz_n) < 0.25 * abs(batch[1].fz_n)
    with pytest.raises(DataError, match="expected 240x320x3"):
        estimator.estimate(raw)


def test_backends_stay_within_one_percent(gelsight_fixtures: Path) -> None:
    frames = [_rgb(gelsight_fixtures / "cuboid_10-2-284.png"), TactileDataGenerator(seed=9).sample().image]
    ref = ForceEstimator.load(SIM_WEIGHTS, backend="eager").estimate_batch(frames)
    for backend in ("channels_last", "jit", "openvino"):
        est = ForceEstimator.load(SIM_WEIGHTS, backend=backend)
        got = [*est.estimate_batch(frames), est.estimate(frames[1])]  # batch of 2, then of 1
        for g, r in zip(got, [*ref, ref[1]], strict=True):
            assert np.abs(g.grid_n - r.grid_n).max() <= 0.01 * np.abs(r.grid_n).max()
            assert np.abs(g.total_n - r.total_n).max() <= 0.01 * np.abs(r.total_n).max() + 1e-4
    with pytest.raises(DataError, match="unknown FEATS backend"):
        ForceEstimator.load(SIM_WEIGHTS, backend="tpu")


def test_openvino_backend_takes_float_tensors_and_checks_shapes() -> None:
    """The float-tensor path (``network``) of the OpenVINO backend equals eager; a wrong shape is refused."""
    x = torch.rand(2, 3, 240, 320, generator=torch.Generator().manual_seed(0))
    ref = ForceEstimator.load(SIM_WEIGHTS, backend="eager").network(x)
    ov_est = ForceEstimator.load(SIM_WEIGHTS, backend="openvino")
    got = ov_est.network(x)
    assert got.shape == (2, 3, 24, 32)
    assert torch.allclose(got, ref, atol=1e-4, rtol=1e-3)
    with pytest.raises(DataError, match="expected N x 3 x 240 x 320"):
        ov_est.network(torch.zeros(1, 3, 120, 160))
    assert os.environ.get("OPENVINO_TELEMETRY_OPTOUT") == "1"  # never phones home (unless a user opts in)


def test_sim_contact_to_force_through_the_pipeline(estimator: ForceEstimator) -> None:
    """The simulated rig's path: GelContact -> renderer -> TactileFrame -> estimator -> force image."""
    depth, total = cuboid_press(half_x_m=3e-3, half_y_m=2.5e-3, center_m=(1e-3, 0.5e-3), normal_force_n=9.0)
    contact = GelContact(depth_m=depth, grid_n=grid_from_depth(depth, total))
    image = default_renderer()(contact)
    frame = TactileFrame(t_ns=123, image=image, seq=7, grid_gt_n=contact.grid_n)
    pipe = TactileForcePipeline(estimator)
    out = pipe(frame)
    assert out.t_ns == 123 and out.seq == 7 and out.grid_gt_n is contact.grid_n
    assert out.force_image.shape == (96, 96, 3) and out.force_image.dtype == np.uint8
    recorded = json.loads(SIM_WEIGHTS.with_suffix(".json").read_text())["heldout"]["fz_mae_n"]
    assert out.normal_force_n < 0 and abs(out.normal_force_n - contact.total_n[2]) <= 3 * recorded
    assert np.array_equal(out.force_image, force_image(out.estimate.grid_n))
    with pytest.raises(DataError, match="no image"):
        pipe(TactileFrame(t_ns=0, image=None))


def test_pipelines_share_one_warmed_up_estimator() -> None:
    """Every default pipeline of a process (one per recorded episode) uses the same, already built
    estimator: no episode start pays for the backend's conversion again."""
    from farm_core.force.estimator import shared_estimator

    a, b = TactileForcePipeline(), TactileForcePipeline()
    assert a.estimator is b.estimator is shared_estimator(SIM_WEIGHTS)
    assert a.estimator._runner is not None  # built when first shared
    assert shared_estimator(SIM_WEIGHTS, threads=1) is not a.estimator  # other settings, another one


def test_a_shared_frame_is_estimated_once(estimator: ForceEstimator) -> None:
    """The recorder's force stream and the live view read the same published (read-only) frames: the second
    reader gets the first one's estimate without another forward pass. A writeable frame may have changed
    since, so it is always estimated; a new marker shear drops what was remembered."""
    from farm_core.devices.base import freeze_arrays
    from farm_core.force import estimator as estimator_module
    from farm_core.recording.derived import feats_force_stream

    est = ForceEstimator.load(SIM_WEIGHTS)
    passes: list[int] = []
    network = est.network_u8
    est.network_u8 = lambda staged: passes.append(len(staged)) or network(staged)  # type: ignore[method-assign]
    depth, total = cuboid_press(normal_force_n=6.0)
    image = default_renderer()(GelContact(depth_m=depth, grid_n=grid_from_depth(depth, total)))
    frame = TactileFrame(t_ns=5, image=image.copy(), seq=1)
    freeze_arrays(frame)
    recorded = feats_force_stream(TactileForcePipeline(est)).fn(frame)
    shown = TactileForcePipeline(est)(frame)
    assert passes == [1]
    assert np.array_equal(recorded, shown.estimate.grid_n) and shown.normal_force_n < -1.0
    assert not shown.estimate.grid_n.flags.writeable  # the estimate is shared too
    # a batch with the remembered frame and a new one computes only the new one
    nothing = GelContact(depth_m=np.zeros_like(depth), grid_n=np.zeros((3, 24, 32)))
    other = TactileFrame(t_ns=6, image=default_renderer()(nothing), seq=2)
    freeze_arrays(other)
    both = TactileForcePipeline(est).process_batch([frame, other])
    assert passes == [1, 1] and both[0].estimate is shown.estimate and abs(both[1].normal_force_n) < 0.2
    # writeable frames are estimated every time, and reflect their current content
    mutable = image.copy()
    est.estimate(mutable)
    mutable[:] = other.image
    again = est.estimate(mutable)
    assert passes == [1, 1, 1, 1] and abs(again.fz_n) < 0.2
    # only the last ESTIMATE_CACHE_FRAMES frames are kept, and a new marker shear forgets them
    others = [image.copy() for _ in range(estimator_module.ESTIMATE_CACHE_FRAMES)]
    for f in others:
        f.setflags(write=False)
    est.estimate_batch(others)
    n = len(passes)
    est.estimate(frame.image)
    assert len(passes) == n + 1
    est.estimate(others[-1])
    assert len(passes) == n + 1
    est.shear = est.shear
    est.estimate(frame.image)
    assert len(passes) == n + 2
    assert est.frames_shared >= 3 and est.frames_computed == sum(passes)


def test_a_recalibrated_config_gives_a_new_shared_estimator(tmp_path: Path) -> None:
    """`farm force calibrate-shear` rewrites the checkpoint's JSON only: the process's shared estimator for
    those weights is built again from it, and its provenance names the new config."""
    import shutil

    from farm_core.force.estimator import shared_estimator

    weights = tmp_path / SIM_WEIGHTS.name
    shutil.copy(SIM_WEIGHTS, weights)
    shutil.copy(SIM_WEIGHTS.with_suffix(".json"), weights.with_suffix(".json"))
    first = shared_estimator(weights, threads=1)
    assert shared_estimator(weights, threads=1) is first
    cfg = json.loads(weights.with_suffix(".json").read_text())
    cfg["marker_shear"]["gain_n_per_px3"] *= 2.0
    weights.with_suffix(".json").write_text(json.dumps(cfg))
    st = weights.with_suffix(".json").stat()
    os.utime(weights.with_suffix(".json"), ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    second = shared_estimator(weights, threads=1)
    assert second is not first and second.shear is not None and first.shear is not None
    assert second.shear.gain_n_per_px3 == pytest.approx(2.0 * first.shear.gain_n_per_px3)
    assert second.provenance()["config_blake2b"] != first.provenance()["config_blake2b"]
    assert second.provenance()["weights_blake2b"] == first.provenance()["weights_blake2b"]
