"""The FEATS network compiled by OpenVINO for the CPU, in fp32.

OpenVINO's CPU plugin runs these unpadded 3x3 convolutions with blocked-layout AVX2/AVX-512 kernels and
fuses conv+ReLU and the skip concatenations; on a 2-core AVX2 machine it takes 0.5-0.7x the time of
PyTorch's channels-last path, with outputs equal to the eager fp32 computation up to float rounding
(``farm bench feats`` measures both). The precision is pinned to fp32 because OpenVINO would otherwise
pick bf16 on CPUs that have it, which moves the grids by more than the 1% the estimator promises.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from farm_core.cache import cache_dir
from farm_core.errors import DataError
from farm_core.force.network import INPUT_SIZE, OUTPUT_SIZE

log = logging.getLogger(__name__)

#: the sources whose code the converted graph is made of: a change to either makes a new cache entry
_NETWORK_SOURCES = ("network.py", "windowed.py")


def conversion_key(model: torch.nn.Module, ov_version: str) -> str:
    """A digest of what OpenVINO's conversion of ``model`` depends on: every parameter and buffer, the
    module's class and its own settings (a windowed network's plan and background), the network's source
    code and the OpenVINO version."""
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{ov_version}|{type(model).__qualname__}".encode())
    for attr in ("background", "_plan", "input_hw"):
        if hasattr(model, attr):
            h.update(repr(getattr(model, attr)).encode())
    here = Path(__file__).resolve().parent
    for name in _NETWORK_SOURCES:
        h.update((here / name).read_bytes())
    for key, tensor in sorted([*model.named_parameters(), *model.named_buffers()], key=lambda kv: kv[0]):
        h.update(key.encode())
        h.update(tensor.detach().to("cpu").contiguous().numpy().tobytes())
    return h.hexdigest()


#: OpenVINO CPU settings: one stream tuned for the latency of a single frame, fp32 throughout. Its threads
#: are not pinned to cores: a pinned thread cannot move off a core the simulation or the renderer holds, and
#: two pinned single-thread requests land on the same core (2 cores: two concurrent requests gave 59.5 ms
#: each pinned, 33 ms each unpinned, against 30 ms for one alone)
_COMPILE_CONFIG: dict[str, Any] = {
    "PERFORMANCE_HINT": "LATENCY",
    "INFERENCE_PRECISION_HINT": "f32",
    "ENABLE_CPU_PINNING": False,
}


class OpenVinoRunner:
    """``model`` is the FEATS network (or its :class:`~farm_core.force.windowed.WindowedFeatsUNet`).
    Callable like the model: N x 3 x 240 x 320 float32 tensor -> N x 3 x 24 x 32 float32 tensor; and
    :meth:`infer_u8` on the N x 240 x 320 x 3 uint8 RGB crops themselves, with the FEATS input scaling
    (/255, NHWC -> NCHW) done inside the compiled graph so no torch op runs (and spins its thread pool)
    next to OpenVINO's.

    The model is converted once and compiled per input kind, for batch 1; a batch runs frame by frame
    (on the CPU a batch is no faster per frame, and the recorder's batches come in every size, each of
    which would otherwise cost a compilation of about a second). An OpenVINO infer request serves one call
    at a time, and the estimator is shared by the view, recorder and controller threads: up to
    ``parallel`` calls run at once, each on its own compiled request (made when a call first finds every
    request busy, about 0.3 s), and further callers wait for one to be free.
    ``threads`` caps the CPU threads of each request (like ``torch.set_num_threads``); ``parallel`` is 1
    unless given (the estimator's default: :func:`farm_core.force.estimator.default_parallel_frames`).

    The conversion (a TorchScript trace and OpenVINO's frontend: about 6 s of CPU on 2 cores) is kept in
    ``cache_dir("openvino")`` under :func:`conversion_key`, so a later process with the same weights and
    code reads the converted graph instead (``cache=False`` always converts).
    """

    def __init__(self, model: torch.nn.Module, threads: int, cache: bool = True, parallel: int | None = None) -> None:
        # model conversion would otherwise start HTTPS requests to OpenVINO's usage telemetry: a lab tool
        # does not phone home (set OPENVINO_TELEMETRY_OPTOUT=0 to allow it)
        os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
        try:
            import openvino as ov
        except ImportError as err:
            raise DataError("the 'openvino' FEATS backend needs the openvino package (pip install openvino)") from err
        self._ov = ov
        self._core = ov.Core()
        #: where the converted graph came from: "converted" or "cache"
        self.source = "converted"
        self._model = self._converted(model.eval(), cache)
        self.threads = max(1, int(threads))
        self.parallel = max(1, int(parallel)) if parallel is not None else 1
        self._config = dict(_COMPILE_CONFIG, INFERENCE_NUM_THREADS=self.threads)
        #: idle infer requests, and how many exist, per input kind (uint8 crops or float tensors)
        self._idle: dict[bool, list[Any]] = {False: [], True: []}
        self._made: dict[bool, int] = {False: 0, True: 0}
        self._cond = threading.Condition()

    def _converted(self, model: torch.nn.Module, cache: bool) -> Any:
        ov = self._ov
        path: Path | None = None
        if cache:
            path = cache_dir("openvino") / f"feats-{conversion_key(model, ov.__version__)}.xml"
            if path.is_file():
                try:
                    converted = self._core.read_model(str(path))
                    self.source = "cache"
                    return converted
                except Exception as err:  # a damaged entry: convert again and replace it
                    log.warning("converted FEATS graph %s is unreadable (%s); converting again", path, err)
        with torch.no_grad():
            converted = ov.convert_model(model, example_input=torch.zeros(1, 3, *INPUT_SIZE))
        if path is not None:
            try:
                # fp32 weights as they are (save_model would halve them to fp16 by default); written under
                # temporary names and renamed, the .xml last, so a reader never finds half an entry
                tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}-{threading.get_ident()}.xml")
                ov.save_model(converted, str(tmp), compress_to_fp16=False)
                os.replace(tmp.with_suffix(".bin"), path.with_suffix(".bin"))
                os.replace(tmp, path)
            except OSError as err:  # a read-only or full cache only costs the next start its conversion
                log.warning("could not keep the converted FEATS graph in %s: %s", path.parent, err)
        return converted

    def _compile(self, u8: bool) -> Any:
        """A new infer request for float NCHW tensors, or (``u8``) for uint8 NHWC crops scaled in the graph."""
        ov = self._ov
        with self._cond:  # callers compile concurrently; the converted model is cloned one at a time
            model = self._model.clone()
        if u8:
            from openvino.preprocess import PrePostProcessor

            ppp = PrePostProcessor(model)
            ppp.input().tensor().set_element_type(ov.Type.u8).set_layout(ov.Layout("NHWC"))
            ppp.input().model().set_layout(ov.Layout("NCHW"))
            ppp.input().preprocess().convert_element_type(ov.Type.f32).scale(255.0)
            model = ppp.build()
        return self._core.compile_model(model, "CPU", self._config).create_infer_request()

    def _acquire(self, u8: bool) -> Any:
        """An idle request of this kind: a free one, a new one while fewer than ``parallel`` exist, or the
        next one another caller releases."""
        with self._cond:
            while not self._idle[u8] and self._made[u8] >= self.parallel:
                self._cond.wait()
            if self._idle[u8]:
                return self._idle[u8].pop()
            self._made[u8] += 1
        try:
            return self._compile(u8)
        except BaseException:
            with self._cond:
                self._made[u8] -= 1
                self._cond.notify()
            raise

    def _release(self, u8: bool, req: Any) -> None:
        with self._cond:
            self._idle[u8].append(req)
            self._cond.notify()

    @property
    def requests(self) -> int:
        """Infer requests compiled so far (of both input kinds)."""
        with self._cond:
            return self._made[False] + self._made[True]

    def _run(self, arr: npt.NDArray[Any], u8: bool) -> npt.NDArray[np.float32]:
        out = np.empty((arr.shape[0], 3, *OUTPUT_SIZE), np.float32)
        req = self._acquire(u8)
        try:
            for i in range(arr.shape[0]):
                out[i] = req.infer({0: arr[i : i + 1]})[0][0]
        finally:
            self._release(u8, req)
        return out

    def infer_u8(self, crops: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        """N x 240 x 320 x 3 uint8 RGB crops -> N x 3 x 24 x 32 float32 normalised network output."""
        if crops.ndim != 4 or tuple(crops.shape[1:]) != (*INPUT_SIZE, 3) or crops.dtype != np.uint8:
            raise DataError(
                f"FEATS crops have shape {tuple(crops.shape)} {crops.dtype}, expected N x {INPUT_SIZE[0]} x "
                f"{INPUT_SIZE[1]} x 3 uint8"
            )
        return self._run(np.ascontiguousarray(crops), u8=True)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or tuple(x.shape[1:]) != (3, *INPUT_SIZE):
            h, w = INPUT_SIZE
            raise DataError(f"FEATS input has shape {tuple(x.shape)}, expected N x 3 x {h} x {w}")
        arr = np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())
        return torch.from_numpy(self._run(arr, u8=False))
