"""FEATS-compatible force estimation: tactile frame -> 3x24x32 force grid (N per cell) and totals (N).

Weights: our safetensors checkpoint with its JSON config (``<name>.safetensors`` + ``<name>.json``, the
JSON holding the normalisation), or a FEATS state dict (``.pt``/``.pth``, loaded with
``torch.load(weights_only=True)``) together with a FEATS ``.npy`` normalisation file.
Sign convention (FEATS): channels (shear x, shear y, normal z); normal z is negative when pressing.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import torch

from farm_core.errors import ConfigurationError, DataError
from farm_core.force.frame_estimates import FrameEstimates, shareable
from farm_core.force.marker_reference import MarkerReference
from farm_core.force.marker_shear import MarkerShear
from farm_core.force.network import INPUT_SIZE, FeatsUNet, check_state_dict
from farm_core.force.normalization import ForceNormalization, load_normalization
from farm_core.force.paths import SIM_WEIGHTS
from farm_core.force.preprocess import (
    CELL_ALIGNED_BACKGROUND_U8,
    BackgroundSwap,
    CellAlignedHighPass,
    ContactHighPass,
    GreyLevels,
    ImageU8,
    check_crop,
    feats_crop,
    grey_levels,
    to_input_tensor,
)
from farm_core.force.windowed import WindowedFeatsUNet

InputTransform = BackgroundSwap | ContactHighPass | CellAlignedHighPass
#: the config keys of the stateless input stages a checkpoint can name
INPUT_STAGES: dict[str, type[ContactHighPass] | type[CellAlignedHighPass]] = {
    "contact_highpass": ContactHighPass,
    "cell_aligned_highpass": CellAlignedHighPass,
}

CHECKPOINT_FORMAT = "farm-feats-v1"


@dataclass(frozen=True)
class FeatsEstimate:
    """One estimate: ``grid_n`` 3x24x32 float32 (shear x, shear y, normal z; N per cell, normal negative
    when pressing) and ``total_n`` (fx, fy, fz) float64 N, the grid sums."""

    grid_n: npt.NDArray[np.float32]
    total_n: npt.NDArray[np.float64]

    @property
    def fx_n(self) -> float:
        return float(self.total_n[0])

    @property
    def fy_n(self) -> float:
        return float(self.total_n[1])

    @property
    def fz_n(self) -> float:
        return float(self.total_n[2])


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors`` or a FEATS ``.pt``/``.pth`` (weights only, no pickle code),
    as float32, and check it has the FEATS layout."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"weights file '{p}' does not exist (a .safetensors or a FEATS .pt/.pth state dict)")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            state = load_file(str(p))
        except Exception as err:  # safetensors raises its own error types
            raise DataError(f"'{p}' is not a readable safetensors file: {err}") from err
    elif p.suffix in (".pt", ".pth"):
        try:
            obj = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises UnpicklingError/RuntimeError for foreign content
            raise DataError(f"'{p}' is not a weights-only torch state dict: {err}") from err
        if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
            obj = obj["state_dict"]
        if not isinstance(obj, Mapping):
            raise DataError(f"'{p}' holds {type(obj).__name__}, expected a state dict (name -> tensor)")
        state = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    else:
        raise DataError(f"weights '{p}': unknown format '{p.suffix}' (use .safetensors, .pt or .pth)")
    check_state_dict(state, str(p))
    return {k: v.float() for k, v in state.items()}


def file_digest(path: str | Path) -> str:
    """BLAKE2b (16 bytes, hex) of a file's bytes: which weights or normalisation a result came from."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_config_path(weights: str | Path) -> Path:
    """The JSON config that sits next to a safetensors checkpoint (same stem, ``.json``)."""
    return Path(weights).with_suffix(".json")


def load_input_transform(weights: str | Path) -> InputTransform | None:
    """The input stage named by a checkpoint's JSON config (``"input_transform": {"background_swap":
    {"reference": PNG next to the weights, "sigma_px": ..}}``), or None (FEATS: raw crops)."""
    cfg_path = checkpoint_config_path(weights)
    if Path(weights).suffix != ".safetensors" or not cfg_path.is_file():
        return None
    named = json.loads(cfg_path.read_text()).get("input_transform") or {}
    for key, stage in INPUT_STAGES.items():
        params = named.get(key)
        if params is not None:
            try:
                return stage(**params)
            except TypeError as err:
                raise DataError(f"{cfg_path}: input stage '{key}' has unknown parameters ({err})") from err
    spec = named.get("background_swap")
    if not spec:
        return None
    ref_path = cfg_path.parent / str(spec["reference"])
    bgr = cv2.imread(str(ref_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{cfg_path}: background reference '{ref_path}' is missing or unreadable (a 320x240 PNG)")
    return BackgroundSwap(np.ascontiguousarray(bgr[..., ::-1]), float(spec.get("sigma_px", 24.0)))


#: the config key of the marker-motion shear of a checkpoint whose input stage hides the marker dots
MARKER_SHEAR_KEY = "marker_shear"


def load_marker_shear(weights: str | Path) -> MarkerShear | None:
    """The marker-motion shear named by a checkpoint's JSON config (``"marker_shear": {"reference_px":
    [[x, y], ...], "gain_n_per_px3": ..}``, see :mod:`farm_core.force.marker_shear`), or None."""
    cfg_path = checkpoint_config_path(weights)
    if Path(weights).suffix != ".safetensors" or not cfg_path.is_file():
        return None
    spec = json.loads(cfg_path.read_text()).get(MARKER_SHEAR_KEY)
    return MarkerShear.from_dict(spec) if spec else None


def save_checkpoint(
    model: FeatsUNet,
    norm: ForceNormalization,
    path: str | Path,
    extra: Mapping[str, Any] | None = None,
    half: bool = True,
    background_reference: ImageU8 | None = None,
    background_sigma_px: float = 24.0,
    input_transform: ContactHighPass | CellAlignedHighPass | None = None,
) -> Path:
    """Write ``path`` (.safetensors, fp16 when ``half``) and its JSON config with the normalisation; with
    ``background_reference`` (240x320x3 RGB) also ``<stem>.background.png`` and a background-swap input
    stage in the config."""
    from safetensors.torch import save_file

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    dtype = torch.float16 if half else torch.float32
    state = {k: v.detach().to("cpu", dtype).contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(p), metadata={"format": CHECKPOINT_FORMAT})
    config = {"format": CHECKPOINT_FORMAT, "architecture": "feats-unet", "normalization": norm.to_dict()}
    if background_reference is not None:
        ref_name = p.with_suffix(".background.png").name
        cv2.imwrite(str(p.parent / ref_name), np.ascontiguousarray(check_crop(background_reference)[..., ::-1]))
        config["input_transform"] = {"background_swap": {"reference": ref_name, "sigma_px": background_sigma_px}}
    if input_transform is not None:
        key = next(k for k, stage in INPUT_STAGES.items() if type(input_transform) is stage)
        config["input_transform"] = {key: input_transform.to_dict()}
    config |= dict(extra or {})
    checkpoint_config_path(p).write_text(json.dumps(config, indent=2) + "\n")
    return p


#: inference backends: "eager" (NCHW fp32), "channels_last" (NHWC fp32), "jit" (traced, frozen and
#: optimised for inference: oneDNN conv+ReLU fusion, pre-packed weights; NHWC fp32), "bf16" (NHWC bfloat16
#: weights and activations, fp32 output), "compile" (torch.compile, inductor), "openvino" (compiled by
#: OpenVINO for the CPU, fp32; see :mod:`farm_core.force.openvino_runner`)
BACKENDS = ("eager", "channels_last", "jit", "bf16", "compile", "openvino")
#: the fastest backend that stays within 1% of eager fp32 on the CPU (``farm bench feats``)
DEFAULT_BACKEND = "openvino"
#: an estimator's default CPU threads (OpenVINO backend) leave this many cores to the rest of the lab
#: (simulation, control loop, web server, recorder) and are at most DEFAULT_MAX_THREADS
SPARE_CORES = 1
DEFAULT_MAX_THREADS = 4


def default_threads() -> int:
    """CPU threads of an estimator not told otherwise: the cores minus :data:`SPARE_CORES`, at least one
    and at most :data:`DEFAULT_MAX_THREADS`. On a machine whose other cores are busy, fewer threads are
    faster: a parallel region waits for its slowest thread, and a thread that lost its core holds up the
    rest (OpenVINO with 2 threads next to one busy core: 59 ms median, 130 ms p95; with 1 thread: 36 ms)."""
    return max(1, min(DEFAULT_MAX_THREADS, (os.cpu_count() or 1) - SPARE_CORES))


def default_parallel_frames(threads: int) -> int:
    """How many frames an OpenVINO estimator of ``threads`` threads per frame computes at once when callers
    ask concurrently: as many as the cores less :data:`SPARE_CORES` hold, at least one (so one on 2 cores,
    where a second frame at once took the simulation's core: ``farm bench stream --feats-workers 2``)."""
    return max(1, ((os.cpu_count() or 1) - SPARE_CORES) // max(1, threads))


#: environment variable naming the torch device of the lab's shared estimators (:func:`shared_estimator`:
#: the recorder's, the live view's and the controller's): ``auto`` (the default), ``cpu``, ``cuda`` or
#: ``cuda:N``
FEATS_DEVICE_ENV = "FARM_FEATS_DEVICE"


def feats_device(choice: str | None = None) -> torch.device:
    """The torch device FEATS runs on for ``choice`` (None: ``$FARM_FEATS_DEVICE``, unset meaning ``auto``).

    ``auto`` is CUDA when torch sees a GPU, else the CPU: on a lab machine with a GPU the network takes
    about a millisecond there against tens of milliseconds on CPU cores that the simulation, the control
    loop and the web server share. ``cuda`` (or ``cuda:N``) without such a GPU, or a name that is not a
    device, raises :class:`ConfigurationError` naming the choices."""
    raw = os.environ.get(FEATS_DEVICE_ENV, "auto") if choice is None else choice
    name = raw.strip().lower()
    if name in ("", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as err:
        raise ConfigurationError(
            f"FEATS device '{raw}' is not a device: use auto, cpu, cuda or cuda:N ({FEATS_DEVICE_ENV})"
        ) from err
    if dev.type not in ("cpu", "cuda"):
        raise ConfigurationError(
            f"FEATS device '{raw}': FEATS runs on cpu or cuda, not {dev.type} ({FEATS_DEVICE_ENV})"
        )
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigurationError(
                f"FEATS device '{raw}': torch sees no CUDA GPU here; use auto or cpu ({FEATS_DEVICE_ENV})"
            )
        if dev.index is not None and dev.index >= count:
            raise ConfigurationError(
                f"FEATS device '{raw}': torch sees {count} CUDA GPU(s), cuda:0 to cuda:{count - 1} ({FEATS_DEVICE_ENV})"
            )
    return dev


#: how many recent read-only frames an estimator remembers the estimates of: over a second of a 25 Hz
#: sensor, the most the recorder's force stream lags the live view by on a loaded machine
ESTIMATE_CACHE_FRAMES = 32

#: backends that run only on the CPU, and what a CUDA estimator uses instead of them
CPU_ONLY_BACKENDS = ("openvino",)
CUDA_FALLBACK_BACKEND = "channels_last"


class ForceEstimator:
    """FEATS force estimation on CPU or CUDA.

    ``estimate(frame)`` takes a 240x320x3 uint8 RGB crop (``raw=True``: a raw sensor frame, FEATS
    preprocessing applied); ``estimate_batch(frames)`` a sequence of them. ``backend`` picks how the
    network runs (:data:`BACKENDS`); every backend stays within 1% of the eager fp32 computation (measured
    by ``farm bench feats``). ``threads`` sets the CPU threads of the OpenVINO backend (None:
    :func:`default_threads`); the torch backends use torch's process-wide count.

    Behind the cell-aligned input stage, whose output is one grey outside the head's centre, the network
    runs as :class:`~farm_core.force.windowed.WindowedFeatsUNet` (the same outputs for 47% of the
    multiply-adds) unless ``windowed=False``; :attr:`model` is always the FEATS module itself.

    ``shear`` (a :class:`~farm_core.force.marker_shear.MarkerShear`): the shear channels come from the
    marker dots' motion instead of the network (for checkpoints whose input stage hides the dots); the
    normal channel stays the network's.
    """

    def __init__(
        self,
        model: FeatsUNet,
        normalization: ForceNormalization,
        device: str | torch.device = "cpu",
        backend: str = DEFAULT_BACKEND,
        input_transform: InputTransform | None = None,
        threads: int | None = None,
        windowed: bool = True,
        shear: MarkerShear | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise DataError(f"unknown FEATS backend '{backend}' (choose one of {', '.join(BACKENDS)})")
        self.device = torch.device(device)
        if backend in CPU_ONLY_BACKENDS and self.device.type != "cpu":
            backend = CUDA_FALLBACK_BACKEND
        self.backend = backend
        self.channels_last = backend not in ("eager", "openvino")
        self.model = model.eval().to(self.device)
        for p in self.model.parameters():
            p.requires_grad_(False)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        #: what the backends run: the model, or the model computed on the window its input can differ in
        self.net: torch.nn.Module = self.model
        if windowed and isinstance(input_transform, CellAlignedHighPass):
            region = input_transform.content_region
            self.net = WindowedFeatsUNet(self.model, region, CELL_ALIGNED_BACKGROUND_U8 / 255.0).to(self.device).eval()
        self.normalization = normalization
        self.input_transform = input_transform
        self._estimates: FrameEstimates[FeatsEstimate] = FrameEstimates(ESTIMATE_CACHE_FRAMES)
        self._shear = shear
        #: the digest of the sensor reference the marker shear registers to (None: the shipped one)
        self.marker_reference_digest: str | None = None
        #: the files the network came from (set by :meth:`load`; see :meth:`provenance`)
        self.weights_source: dict[str, str] = {}
        self.threads = threads
        self._runner: Any = None
        self._runner_lock = threading.Lock()
        self._input_dtype = torch.float32

    @property
    def shear(self) -> MarkerShear | None:
        """The marker shear (None: the network's shear channels)."""
        return self._shear

    @shear.setter
    def shear(self, shear: MarkerShear | None) -> None:
        self._shear = shear
        self._estimates.clear()  # estimates made with the old one no longer hold

    def warm_up(self) -> ForceEstimator:
        """Build the backend now (trace, convert, compile: up to seconds), not on the first frame."""
        self._get_runner()
        return self

    def _get_runner(self, x: torch.Tensor | None = None) -> Any:
        """The built backend; ``x`` is an example input for tracing (default: a zero frame)."""
        if self._runner is not None:
            return self._runner
        with self._runner_lock:  # threads sharing the estimator build it once
            if self._runner is None:
                self._build_runner(x if x is not None else torch.zeros(1, 3, *INPUT_SIZE, device=self.device))
        return self._runner

    def _build_runner(self, x: torch.Tensor) -> None:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.backend in ("eager", "channels_last"):
            self._runner = self.net
        elif self.backend == "bf16":
            self._runner = self.net.to(torch.bfloat16)
            self._input_dtype = torch.bfloat16
        elif self.backend == "openvino":
            from farm_core.force.openvino_runner import OpenVinoRunner

            threads = self.threads or default_threads()
            self._runner = OpenVinoRunner(self.net, threads=threads, parallel=default_parallel_frames(threads))
        elif self.backend == "jit":
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # jit.trace is deprecated in favour of torch.compile/export
                traced = torch.jit.trace(self.net, x, check_trace=False)
                frozen = torch.jit.freeze(traced)
                self._runner = torch.jit.optimize_for_inference(frozen) if self.device.type == "cpu" else frozen
        else:  # compile
            self._runner = torch.compile(self.net, dynamic=False)

    def network(self, x: torch.Tensor) -> torch.Tensor:
        """Raw (normalised) network output N x 3 x 24 x 32 float32 for input N x 3 x 240 x 320: the input
        stage's output (when there is one) as :func:`to_input_tensor` makes it."""
        with torch.inference_mode():
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            runner = self._get_runner(x)
            return runner(x.to(self._input_dtype)).float()

    @classmethod
    def load(
        cls,
        weights: str | Path = SIM_WEIGHTS,
        norm: str | Path | None = None,
        device: str | torch.device = "cpu",
        backend: str = DEFAULT_BACKEND,
        threads: int | None = None,
        windowed: bool = True,
    ) -> ForceEstimator:
        """Load weights (.safetensors with its JSON config, or a FEATS .pt/.pth) and a normalisation file
        (required for .pt/.pth; for .safetensors the config next to it is used unless ``norm`` is given)."""
        state = load_state_dict(weights)
        if norm is not None:
            normalization = load_normalization(norm)
        else:
            cfg = checkpoint_config_path(weights)
            if Path(weights).suffix != ".safetensors" or not cfg.is_file():
                raise DataError(
                    f"no normalisation for '{weights}': pass norm= (a FEATS .npy or JSON with grid_x/grid_y/grid_z)"
                    f" or put the checkpoint config at '{cfg}'"
                )
            normalization = load_normalization(cfg)
        model = FeatsUNet()
        model.load_state_dict(state, strict=True)
        transform = load_input_transform(weights)
        est = cls(
            model,
            normalization,
            device=device,
            backend=backend,
            input_transform=transform,
            threads=threads,
            windowed=windowed,
            shear=load_marker_shear(weights),
        )
        source = {"weights": Path(weights).name, "weights_blake2b": file_digest(weights)}
        cfg_path = checkpoint_config_path(weights)
        if cfg_path.is_file():  # normalisation, input stage and shear gain live there (calibrate-shear edits it)
            source |= {"config": cfg_path.name, "config_blake2b": file_digest(cfg_path)}
        if norm is not None:
            source |= {"normalization": Path(norm).name, "normalization_blake2b": file_digest(norm)}
        est.weights_source = source
        return est

    def provenance(self) -> dict[str, Any]:
        """What the estimates come from, for an episode's metadata (JSON-ready): the weights file and its
        digest (None for a network built in memory), its config JSON's (normalisation, input stage, shear
        gain) and a separate normalisation file's when one was given, the input stage, the device type and
        backend the network ran on, where shear comes from, and the digest of the sensor's own marker
        reference (None: the shipped pattern)."""
        stage = type(self.input_transform).__name__ if self.input_transform is not None else None
        return {
            "estimator": "FEATS",
            "weights": None,
            "weights_blake2b": None,
            **self.weights_source,
            "input_stage": stage,
            "device": self.device.type,
            "backend": self.backend,
            "shear": "marker dots" if self.shear is not None else "network",
            "marker_reference": self.marker_reference_digest if self.shear is not None else None,
        }

    def set_marker_reference(self, nocontact: ImageU8, raw: bool = False) -> None:
        """Take the marker-dot pattern of this sensor from a frame without contact (240x320x3 uint8 RGB
        crop; ``raw``: a raw sensor frame), keeping the shear gain; only for estimators with a marker
        shear (raises :class:`DataError` otherwise)."""
        if self.shear is None:
            raise DataError("these weights read shear from the network, not from marker dots: no reference to set")
        crop = self.crops([nocontact], raw)[0]
        self.shear = MarkerShear.from_frame(crop, self.shear.gain_n_per_px3, self.shear.dot_ratio)
        self.marker_reference_digest = MarkerReference.of(crop).digest

    @staticmethod
    def crops(frames: Sequence[ImageU8], raw: bool = False) -> list[ImageU8]:
        """The 240x320x3 uint8 RGB crops of ``frames`` (``raw``: FEATS preprocessing first)."""
        return [feats_crop(np.asarray(f)) if raw else check_crop(np.asarray(f)) for f in frames]

    def staged(self, frames: Sequence[ImageU8], raw: bool = False) -> list[ImageU8]:
        """What the network is fed, as 240x320x3 uint8 RGB: the crops (``raw``: FEATS preprocessing first)
        through the input stage when there is one."""
        return self._stage(self.crops(frames, raw))

    def _stage(self, crops: list[ImageU8], levels: Sequence[GreyLevels] | None = None) -> list[ImageU8]:
        t = self.input_transform
        if t is None:
            return crops
        if levels is not None and isinstance(t, ContactHighPass | CellAlignedHighPass):
            return [t(c, lv) for c, lv in zip(crops, levels, strict=True)]
        return [t(c) for c in crops]

    def network_u8(self, staged: Sequence[ImageU8]) -> npt.NDArray[np.float32]:
        """Normalised network output N x 3 x 24 x 32 for :meth:`staged` images, the way
        :meth:`estimate_batch` computes it (OpenVINO: the uint8 images go into the compiled graph)."""
        if self.backend == "openvino":
            return np.asarray(self._get_runner().infer_u8(np.stack(staged)), dtype=np.float32)
        x = to_input_tensor(list(staged), channels_last=self.channels_last).to(self.device)
        return self.network(x).cpu().numpy().astype(np.float32, copy=False)

    def estimate_batch(self, frames: Sequence[ImageU8], raw: bool = False) -> list[FeatsEstimate]:
        """Estimates for a batch of frames (one forward pass for those not estimated recently).

        A read-only frame (devices publish their images read-only, :func:`farm_core.devices.base.freeze_arrays`)
        that is one of the last :data:`ESTIMATE_CACHE_FRAMES` this estimator saw, or that another thread is
        estimating, gets that estimate, read-only itself (:mod:`farm_core.force.frame_estimates`): the
        recorder and the live view read the same frames, and each is estimated once. Writeable frames are
        always computed (their content may have changed since).
        """

        def compute(indices: list[int]) -> list[FeatsEstimate]:
            estimates = self._compute_batch([frames[i] for i in indices], raw)
            for i, e in zip(indices, estimates, strict=True):
                if shareable(frames[i]):  # the estimate is shared by every caller that gets it
                    e.grid_n.setflags(write=False)
                    e.total_n.setflags(write=False)
            return estimates

        return self._estimates.get(frames, raw, compute)

    @property
    def frames_computed(self) -> int:
        """Frames estimated by a forward pass so far."""
        return self._estimates.computed

    @property
    def frames_shared(self) -> int:
        """Frames given an estimate made for another caller so far."""
        return self._estimates.shared

    def _compute_batch(self, frames: Sequence[ImageU8], raw: bool) -> list[FeatsEstimate]:
        if len(frames) == 0:
            return []
        crops = self.crops(frames, raw)
        # the high-pass stages and the marker shear compare pixels with the same local brightness: once
        shear = self.shear  # once: a new one set meanwhile applies from the next batch
        shares = shear is not None and isinstance(self.input_transform, ContactHighPass | CellAlignedHighPass)
        levels = [grey_levels(c) for c in crops] if shares else None
        out = self.network_u8(self._stage(crops, levels))
        g = self.normalization.unnormalize(out).astype(np.float32, copy=False)
        if shear is not None:
            for i, crop in enumerate(crops):
                g[i, :2] = shear.grids(crop, g[i, 2], levels[i] if levels is not None else None)
        totals = g.reshape(g.shape[0], 3, -1).sum(axis=2, dtype=np.float64)
        return [FeatsEstimate(grid_n=g[i], total_n=totals[i]) for i in range(g.shape[0])]

    def estimate(self, frame: ImageU8, raw: bool = False) -> FeatsEstimate:
        """Estimate for one frame (240x320x3 uint8 RGB crop; ``raw=True`` for a raw sensor frame)."""
        return self.estimate_batch([frame], raw=raw)[0]


_SHARED: dict[tuple[str, float, float, str | None, str, int | None, str | None, str], ForceEstimator] = {}
_SHARED_LOCK = threading.Lock()


def shared_estimator(
    weights: str | Path = SIM_WEIGHTS,
    norm: str | Path | None = None,
    backend: str = DEFAULT_BACKEND,
    threads: int | None = None,
    marker_reference: MarkerReference | None = None,
    device: str | None = None,
) -> ForceEstimator:
    """The process's one estimator for these weights (and the modification times of them and their
    config JSON, which ``farm force calibrate-shear`` rewrites), normalisation,
    backend, threads, sensor and device, loaded and warmed up on first use. ``marker_reference``: the
    sensor's own no-contact pattern (:attr:`~farm_core.devices.interfaces.TactileSensor.marker_reference`),
    which the marker shear then registers to (ignored by weights that read shear from the network).
    ``device``: see :func:`feats_device` (None: ``$FARM_FEATS_DEVICE``, by default CUDA when present; a
    CPU-only backend such as OpenVINO runs as :data:`CUDA_FALLBACK_BACKEND` there).

    The recorder (a new pipeline per episode), the live view and the controller share it, so the backend
    is built once per process rather than at every episode start (OpenVINO's conversion takes about two
    seconds of mostly Python work, which would otherwise hold up the web server each time). Calls are
    thread-safe.
    """
    p = Path(weights).resolve()
    mtime = p.stat().st_mtime if p.is_file() else -1.0
    # weights that read shear from the network ignore a reference: one estimator for every sensor
    reference = marker_reference if marker_reference is not None and load_marker_shear(p) is not None else None
    digest = reference.digest if reference is not None else None
    cfg = checkpoint_config_path(p)
    cfg_mtime = cfg.stat().st_mtime if cfg.is_file() else -1.0
    dev = feats_device(device)
    norm_key = str(Path(norm).resolve()) if norm is not None else None
    key = (str(p), mtime, cfg_mtime, norm_key, backend, threads, digest, str(dev))
    with _SHARED_LOCK:
        est = _SHARED.get(key)
        if est is None:
            est = ForceEstimator.load(p, norm, device=dev, backend=backend, threads=threads)
            if reference is not None:
                est.set_marker_reference(reference.image)
            _SHARED[key] = est.warm_up()
        return est
