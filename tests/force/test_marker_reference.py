"""A tactile sensor's own marker reference: checked on real and simulated frames, saved and loaded, given to
the GelSight driver by its rig settings, captured by ``farm calibrate tactile-reference`` on the simulated
rig, and used by the force pipeline, the recorder's force stream and the live view for that sensor."""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from app.cli.main import main as cli
from farm_core.devices.gelsight import GelSightMini
from farm_core.devices.samples import TactileFrame
from farm_core.errors import CalibrationError, ConfigurationError, DataError
from farm_core.force.marker_reference import (
    MIN_REFERENCE_DOTS,
    MarkerReference,
    check_reference,
    load_marker_reference,
    reference_from_frames,
    save_marker_reference,
)
from farm_core.force.marker_shear import detect_markers
from sim.tactile.dataset import TactileDataGenerator
from sim.tactile.render import GelSightRenderer, RenderConfig, default_appearance


def _rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path))
    assert bgr is not None, path
    return np.ascontiguousarray(bgr[..., ::-1])


def _no_contact_frames(n: int, seed: int = 3) -> list[np.ndarray]:
    renderer = GelSightRenderer(default_appearance(), RenderConfig(seed=seed))
    flat = np.zeros((240, 320), np.float32)
    return [renderer.render(flat) for _ in range(n)]


def test_a_no_contact_frame_is_a_reference_and_a_press_or_a_dark_gel_is_not(gelsight_fixtures: Path) -> None:
    check = check_reference(_rgb(gelsight_fixtures / "nocontact_rgb.png"))
    assert check.dots == 63 and abs(check.pitch_px - 32.0) < 1.0 and check.lattice_residual_px < 2.0
    with pytest.raises(CalibrationError, match="touches the gel"):
        check_reference(_rgb(gelsight_fixtures / "cuboid_10-2-284.png"))
    with pytest.raises(CalibrationError, match=f"at least {MIN_REFERENCE_DOTS}"):
        check_reference(np.full((240, 320, 3), 90, np.uint8))  # LEDs off: no dots
    gen = TactileDataGenerator(seed=9)
    presses = [s for s in (gen.sample() for _ in range(30)) if -s.total_n[2] > 2.0]
    rejected = 0
    for s in presses:
        try:
            check_reference(s.image)
        except CalibrationError:
            rejected += 1
    assert len(presses) >= 15 and rejected >= 0.9 * len(presses)


def test_the_median_reference_saves_and_loads_back(tmp_path: Path) -> None:
    frames = _no_contact_frames(9)
    ref, check = reference_from_frames(frames)
    assert check.dots >= MIN_REFERENCE_DOTS and ref.image.shape == (240, 320, 3)
    # the median removes the camera noise: closer to every frame than the frames are to each other
    spread = min(np.abs(a.astype(int) - b.astype(int)).mean() for a, b in itertools.pairwise(frames))
    assert max(np.abs(ref.image.astype(int) - f.astype(int)).mean() for f in frames) < spread
    with pytest.raises(ValueError):
        ref.image[0, 0, 0] = 1  # read-only: its digest stays true
    path = save_marker_reference(ref, tmp_path / "ref.png")
    loaded = load_marker_reference(path)
    assert loaded.digest == ref.digest and np.array_equal(loaded.image, ref.image)
    # a raw sensor frame (the pad inside a border) gets the FEATS crop first
    raw = cv2.copyMakeBorder(cv2.resize(ref.image, (640, 480)), 96, 96, 127, 128, cv2.BORDER_REPLICATE)
    cv2.imwrite(str(tmp_path / "raw.png"), raw[..., ::-1])
    from_raw = load_marker_reference(tmp_path / "raw.png").image
    assert from_raw.shape == (240, 320, 3) and np.abs(from_raw.astype(int) - ref.image.astype(int)).mean() < 3
    with pytest.raises(DataError, match="missing or not an image"):
        load_marker_reference(tmp_path / "nope.png")
    with pytest.raises(CalibrationError, match="no tactile frames"):
        reference_from_frames([])


def test_the_gelsight_driver_loads_its_reference_from_the_rig_settings(tmp_path: Path, gelsight_fixtures: Path) -> None:
    ref = save_marker_reference(MarkerReference.of(_rgb(gelsight_fixtures / "nocontact_rgb.png")), tmp_path / "r.png")
    sensor = GelSightMini.from_settings("tactile", {"source": str(ref), "raw": False, "marker_reference": str(ref)})
    assert sensor.marker_reference is not None
    assert sensor.marker_reference.digest == load_marker_reference(ref).digest
    assert GelSightMini.from_settings("tactile", {"source": str(ref)}).marker_reference is None
    cv2.imwrite(str(tmp_path / "pressed.png"), _rgb(gelsight_fixtures / "cuboid_10-2-284.png")[..., ::-1])
    for bad, why in ((tmp_path / "missing.png", "missing"), (tmp_path / "pressed.png", "touches the gel")):
        with pytest.raises(ConfigurationError, match=why):
            GelSightMini.from_settings("tactile", {"source": str(ref), "marker_reference": str(bad)})


def test_the_pipeline_recorder_and_view_register_the_shear_to_the_sensors_pattern(tmp_path: Path) -> None:
    from app.live import LiveView, LiveViewConfig, RigOnlyRuntime
    from app.live.force_worker import default_feats_weights
    from farm_core.force.pipeline import TactileForcePipeline
    from farm_core.recording.derived import feats_force_stream
    from farm_core.rig import RigConfig, build_rig
    from sim.rig import sim_world

    other = _other_sensor(seed=1)
    ref, _ = reference_from_frames([other.render(np.zeros((240, 320), np.float32)) for _ in range(5)])
    sensor = SimpleNamespace(marker_reference=ref)
    pipe = TactileForcePipeline.for_sensor(sensor)
    est = pipe.estimator
    assert est.marker_reference_digest == ref.digest and est.shear is not None
    assert np.allclose(est.shear.reference_px, detect_markers(ref.image, est.shear.dot_ratio))
    # one estimator per sensor pattern, shared; a sensor without its own keeps the shipped reference
    shipped = TactileForcePipeline.for_sensor(None)
    assert TactileForcePipeline.for_sensor(sensor).estimator is est
    assert shipped.estimator is not est and shipped.estimator.marker_reference_digest is None
    # a press with shear seen by that sensor: registered to its own pattern (not the shipped one), it reads
    # the shear (how much better than the shipped pattern on average: test_another_sensor_reads_shear_...)
    gen = TactileDataGenerator(seed=4)
    sample = next(s for s in iter(gen.sample, None) if s.shear_m is not None and -s.total_n[2] > 6.0)
    frame = TactileFrame(t_ns=0, image=other.render(sample.depth_m, sample.shear_m), seq=0)
    own, theirs = pipe(frame).estimate.total_n[:2], shipped(frame).estimate.total_n[:2]
    assert np.abs(own - sample.total_n[:2]).max() < 0.05 * np.hypot(*sample.total_n[:2])
    assert np.abs(own - theirs).max() > 1e-3
    # the recorder's force stream for that sensor
    stream = feats_force_stream(sensor=sensor)
    grid = stream.fn(frame)
    assert grid is not None and np.allclose(grid, pipe(frame).estimate.grid_n)
    # the episode's metadata will say which weights and which marker reference computed it
    from farm_core.force.estimator import SIM_WEIGHTS, file_digest

    assert stream.provenance["weights"] == SIM_WEIGHTS.name
    assert stream.provenance["weights_blake2b"] == file_digest(SIM_WEIGHTS)
    assert stream.provenance["config_blake2b"] == file_digest(SIM_WEIGHTS.with_suffix(".json"))
    assert stream.provenance["marker_reference"] == ref.digest and stream.provenance["shear"] == "marker dots"
    assert feats_force_stream(sensor=None).provenance["marker_reference"] is None
    # the live view picks the pipeline of the frame's rig's sensor
    rig = build_rig(RigConfig(name="sim", kind="sim", sim={"realtime": True, "camera_width": 160, "camera_height": 90}))
    view = LiveView(RigOnlyRuntime(rig), LiveViewConfig(port=0, feats_weights=default_feats_weights()))
    try:
        view.force.load_feats()  # what the view's loader thread runs
        g, fz, source = view.force_of(frame, SimpleNamespace(tactile=sensor))  # type: ignore[arg-type]
        assert source == "feats" and g is not None and np.allclose(g, grid) and fz == pytest.approx(grid[2].sum())
        assert list(view.force.sensor_pipelines) == [ref.digest]
        g_rig, _, _ = view.force_of(frame, rig)  # the simulated sensor has no reference of its own
        assert g_rig is not None and np.allclose(g_rig, shipped(frame).estimate.grid_n)
    finally:
        view.close()
        sim_world(rig).close()


def test_calibrate_tactile_reference_on_the_simulated_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["calibrate", "tactile-reference", "--rig", "sim", "--yes", "--json", "--frames", "6"]
    assert cli([*argv, "--calibration-dir", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    png = Path(out["result"]["image"])
    assert png == tmp_path / "tactile_reference.png" and out["result"]["frames"] == 6
    assert out["result"]["dots"] >= MIN_REFERENCE_DOTS and out["rig_setting"] == f'marker_reference = "{png}"'
    assert load_marker_reference(png).digest == out["result"]["digest"]
    # the printed line is valid TOML that a GelSight Mini's settings take as they are
    setting = tomllib.loads(out["rig_setting"])
    sensor = GelSightMini.from_settings("tactile", {"source": str(png), "raw": False, **setting})
    assert sensor.marker_reference is not None and sensor.marker_reference.digest == out["result"]["digest"]
    record = json.loads((tmp_path / "tactile_reference.json").read_text())
    assert record["kind"] == "tactile-reference" and record["result"]["digest"] == out["result"]["digest"]
    assert len(list(tmp_path.glob("tactile_reference-*.png"))) == 1  # the timestamped copy


def _other_sensor(seed: int = 0, amplitude_px: float = 2.0, scale_px: int = 24) -> GelSightRenderer:
    """The simulated sensor with another sensor's dot pattern: the dots moved by a smooth random field of up
    to ``amplitude_px`` (each Mini's pattern is irregular by about that much)."""
    from sim.tactile.render import Appearance

    base, rng = default_appearance(), np.random.default_rng(seed)
    h, w = base.dot_alpha.shape[:2]

    def field() -> np.ndarray:
        coarse = rng.normal(size=(h // scale_px + 2, w // scale_px + 2)).astype(np.float32)
        f = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        return np.asarray(f / np.abs(f).max() * amplitude_px, np.float32)

    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    mx, my = xs + field(), ys + field()
    moved = Appearance(
        gel_rgb=base.gel_rgb,
        dot_alpha=np.asarray(
            cv2.remap(base.dot_alpha, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
        ),
        dot_rgb=np.asarray(
            cv2.remap(base.dot_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), np.float32
        ),
    )
    return GelSightRenderer(moved, RenderConfig(seed=seed + 5))


def test_another_sensor_reads_shear_with_its_own_reference() -> None:
    from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator
    from sim.tactile.dataset import DatasetConfig

    sensor = _other_sensor()
    ref, _ = reference_from_frames([sensor.render(np.zeros((240, 320), np.float32)) for _ in range(5)])
    shipped = ForceEstimator.load(SIM_WEIGHTS)
    own = ForceEstimator.load(SIM_WEIGHTS)
    own.set_marker_reference(ref.image)
    gen = TactileDataGenerator(DatasetConfig(randomize_appearance=False), seed=21)
    errors: dict[str, list[float]] = {"shipped": [], "own": []}
    truth: list[float] = []
    while len(truth) < 16:
        s = gen.sample()
        if s.shear_m is None:
            continue
        image = sensor.render(s.depth_m, s.shear_m)
        truth.append(float(np.hypot(*s.total_n[:2])))
        for name, est in (("shipped", shipped), ("own", own)):
            errors[name].append(float(np.abs(est.estimate(image).total_n[:2] - s.total_n[:2]).mean()))
    shipped_mae, own_mae = np.mean(errors["shipped"]), np.mean(errors["own"])
    # against the shipped pattern the still dots are off by the patterns' difference, which reads as shear
    assert own_mae < 0.1 * np.mean(truth) and own_mae < 0.4 * shipped_mae, (own_mae, shipped_mae, np.mean(truth))


def test_the_server_preloads_the_estimator_of_a_sensor_with_its_own_reference() -> None:
    from app.services.default_adapters import preload_sensor_estimator
    from farm_core.force import estimator as estimator_module

    other = _other_sensor(seed=2)
    ref, _ = reference_from_frames([other.render(np.zeros((240, 320), np.float32)) for _ in range(3)])

    def built() -> bool:
        return any(e.marker_reference_digest == ref.digest for e in estimator_module._SHARED.values())

    assert not built()
    preload_sensor_estimator(SimpleNamespace(marker_reference=None))  # nothing to build
    assert not built()
    preload_sensor_estimator(SimpleNamespace(marker_reference=ref))
    assert built()


def test_calibrate_and_doctor_a_gelsight_mini_through_its_driver(
    tmp_path: Path, gelsight_fixtures: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The hardware path: the GelSight driver reads frames (a looped image source, through the same
    cv2.VideoCapture code as a live sensor), the calibration makes the reference, the rig file takes it and
    the doctor reports it."""
    source = tmp_path / "frames"
    source.mkdir()
    nocontact = _rgb(gelsight_fixtures / "nocontact_rgb.png")
    for i in range(3):
        cv2.imwrite(str(source / f"{i:03d}.png"), nocontact[..., ::-1])
    rig_text = f"""name = "gel-lab"
kind = "hardware"
[devices.tactile]
driver = "gelsight_mini"
source = "{source / "%03d.png"}"
raw = false
loop = true
rate_hz = 50.0
"""
    rig = tmp_path / "lab.toml"
    rig.write_text(rig_text)
    assert cli(["doctor", "--rig", str(rig), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["devices"]["tactile"]["marker_reference"].startswith("shipped")
    calib = tmp_path / "calibration"
    argv = ["calibrate", "tactile-reference", "--rig", str(rig), "--yes", "--json", "--calibration-dir", str(calib)]
    assert cli([*argv, "--frames", "5"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["result"]["dots"] == 63 and out["result"]["sensor"] == "gel-lab.tactile"
    rig.write_text(rig_text + out["rig_setting"] + "\n")
    assert cli(["doctor", "--rig", str(rig), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["devices"]["tactile"]["marker_reference"] == f"own ({out['result']['digest']})"
    # a pressed gel is no reference: the capture fails and nothing is written over the saved one
    pressed = _rgb(gelsight_fixtures / "cuboid_10-2-284.png")
    for i in range(3):
        cv2.imwrite(str(source / f"{i:03d}.png"), pressed[..., ::-1])
    before = (calib / "tactile_reference.png").read_bytes()
    capsys.readouterr()
    assert cli([*argv, "--frames", "3"]) == 2
    assert "touches the gel" in capsys.readouterr().err
    assert (calib / "tactile_reference.png").read_bytes() == before
