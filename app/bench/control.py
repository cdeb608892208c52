"""25 Hz gripper control loop jitter while policy inference at the paper's cost runs concurrently.

The policy runner (:class:`farm_core.control.runner.PolicyRunner`, real-time mode) drives the analytic
spring model rig in wall-clock time: the dual-mode controller steps on every 25 Hz tactile frame, the
policy ticks at 7 Hz, and the next chunk is inferred concurrently: by default in a child process
(:class:`farm_core.control.inference_process.ProcessChunkPolicy`, one torch thread, lowered priority), as a
deployment runs it, so inference never holds the control process's interpreter lock; ``--inference
thread`` keeps it on a thread for comparison. The inference load is the paper-configuration FARM diffusion
policy from :mod:`farm_core.policy` (ResNet-18 per image, U-Net with down dims 512-1024-2048, DDIM 10
steps; random weights: the cost is the same), by default with the fp16 FastSampler, when that
package is there, else a torch workload of comparable cost (two ResNet-18 and ten passes of a 1D conv
stack). Its output is
discarded; the executed actions come from a scripted grasp-and-hold policy so the model stays in its
workspace. ``load`` in the result says which load ran.

Reported: ``p50_ms``/``p99_ms``/``max_ms`` of the control period's deviation from 40 ms (jitter),
``ticks_waiting_on_inference`` (policy ticks that found no action because the next chunk had not arrived;
the ticks themselves never block), inference times, and the same jitter without a load as a baseline.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np
import torch

from app.cli.output import progress
from farm_core.control.actions import ActionLayout
from farm_core.control.observation import VariantObservationBuilder
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig, RunResult
from farm_core.control.scripted import GoToPolicy
from farm_core.control.spring_model import SpringGripperParams, build_spring_rig
from farm_core.datasets.schema import ACTION, STATE, Stats, Variant, variant_schema
from farm_core.eval.spring_grasp_task import grid_force_image

CONTROL_PERIOD_S = 0.04
TARGET_P99_MS = 4.0
VARIANT: Variant = "farm"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of control with the inference load")
    parser.add_argument("--baseline-duration", type=float, default=5.0, help="seconds without a load (0: skip)")
    parser.add_argument(
        "--load",
        choices=("auto", "paper", "synthetic", "none"),
        default="auto",
        help="auto: the paper policy from farm_core.policy if importable, else synthetic",
    )
    parser.add_argument("--device", default="auto", help="torch device for the load: auto, cpu, cuda")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for the load (<= 2 on shared hosts)")
    parser.add_argument(
        "--inference",
        choices=("process", "thread"),
        default="process",
        help="process: the load runs in a child process (farm_core.control.inference_process, as deployed); "
        "thread: on a thread of the control process",
    )
    parser.add_argument(
        "--fast",
        choices=("auto", "none", "fp32", "fp16", "bf16", "int8"),
        default="auto",
        help="attach farm_core.policy.fast.FastSampler at this precision (paper load only); auto: fp16 (its "
        "actions match fp32 to ~2e-3, `farm bench policy`; batch-1 inference is bound by reading the U-Net's "
        "weights, which fp16 halves)",
    )


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _neutral_stats() -> dict[str, Stats]:
    stats: dict[str, Stats] = {}
    for name, spec in variant_schema(VARIANT).features.items():
        if spec.kind == "image":
            stats[name] = Stats([0.0] * 3, [1.0] * 3, [0.5] * 3, [0.25] * 3)
        else:
            d = spec.shape[0]
            stats[name] = Stats([-1.0] * d, [1.0] * d, [0.0] * d, [0.5] * d)
    return stats


def _paper_policy(device: torch.device, fast: str) -> tuple[Any, str]:
    from farm_core.policy.config import features_for_variant, policy_config_from_features
    from farm_core.policy.diffusion import DiffusionPolicy

    cfg = policy_config_from_features(VARIANT, features_for_variant(VARIANT), "paper")
    policy = DiffusionPolicy(cfg, _neutral_stats()).to(device)
    policy.eval()
    desc = f"farm_core.policy DiffusionPolicy, paper config ({policy.num_parameters() / 1e6:.1f} M parameters)"
    if fast != "none":
        from farm_core.policy.fast import FastSampler

        policy.set_fast_inference(FastSampler(policy, precision=fast))  # type: ignore[arg-type]
        desc += f", FastSampler {fast}"
    return policy, desc


class _SyntheticLoad:
    """Two ResNet-18 on 2x96x96 images and ten passes of a 1D conv stack of ~paper U-Net width."""

    def __init__(self, device: torch.device) -> None:
        import torchvision

        self.device = device
        self.encoders = [torchvision.models.resnet18(weights=None).to(device).eval() for _ in range(2)]
        layers: list[torch.nn.Module] = []
        ch = 11
        for width in (512, 1024, 2048, 2048, 1024, 512):
            layers += [torch.nn.Conv1d(ch, width, 5, padding=2), torch.nn.Mish()]
            ch = width
        layers.append(torch.nn.Conv1d(ch, 11, 5, padding=2))
        self.unet = torch.nn.Sequential(*layers).to(device).eval()

    @torch.inference_mode()
    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        imgs = torch.zeros(2, 3, 96, 96, device=self.device)
        for enc in self.encoders:
            enc(imgs)
        x = torch.randn(1, 11, 32, device=self.device)
        for _ in range(10):
            x = self.unet(x)
        return np.asarray(x[0, :, :16].T.float().cpu().numpy())


def fast_precision(fast: str) -> str:
    """The FastSampler precision for ``--fast``; "auto" is fp16, which holds accuracy and halves the weight
    traffic on the CPU and on CUDA alike."""
    return "fp16" if fast == "auto" else fast


def build_load(choice: str, device_name: str, fast: str) -> tuple[Any, str]:
    """The inference load ``choice`` (auto, paper or synthetic) on ``device_name`` and its description;
    module-level so that the inference child process can build it."""
    device = _device(device_name)
    fast = fast_precision(fast)
    if choice in ("auto", "paper"):
        try:
            return _paper_policy(device, fast)
        except ImportError as err:
            if choice == "paper":
                raise
            progress(f"bench control: farm_core.policy not importable ({err}); using the synthetic load")
    load = _SyntheticLoad(device)
    return load, "synthetic torch workload (2x ResNet-18 + 10 passes of a 512-2048 wide conv1d stack)"


class _SyncedLoad:
    """The load whose ``predict_chunk`` returns only once the device has finished (CUDA is asynchronous),
    built in whichever process runs it (the inference child, or this one with ``--inference thread``)."""

    def __init__(self, choice: str, device_name: str, fast: str) -> None:
        self.load, self.description = build_load(choice, device_name, fast)
        self.device = _device(device_name)

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        out = self.load.predict_chunk(obs)
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        return np.asarray(out)


class _LoadedPolicy:
    """Runs ``load.predict_chunk`` (its cost) and returns the scripted policy's chunk."""

    def __init__(self, load: Any, scripted: GoToPolicy) -> None:
        self.load = load
        self.scripted = scripted
        self.times_s: list[float] = []

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        self.load.predict_chunk(obs)
        self.times_s.append(time.perf_counter() - t0)
        return self.scripted.predict_chunk(obs)


def _run(policy: Any, duration_s: float) -> RunResult:
    T0 = np.eye(4)
    T0[:3, 3] = (0.5, 0.0, 0.3)
    rig, model = build_spring_rig(SpringGripperParams(object_width_m=0.03), realtime=True, T_base_ee0=T0)
    rig.connect()
    model.start_realtime()
    try:
        layout = ActionLayout.for_variant(VARIANT)
        runner = PolicyRunner(
            rig,
            policy,
            layout,
            VariantObservationBuilder(VARIANT, force_image_fn=grid_force_image),
            config=RunnerConfig(max_duration_s=duration_s + 1.0),
        )
        return runner.run_realtime(duration_s=duration_s)
    finally:
        model.stop()
        rig.disconnect()


def _jitter_ms(res: RunResult, period_s: float) -> dict[str, float]:
    periods = np.asarray(res.control_periods_s[1:] if len(res.control_periods_s) > 1 else res.control_periods_s)
    if periods.size == 0:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"), "ticks": 0}
    dev = np.abs(periods - period_s) * 1e3
    return {
        "p50_ms": float(np.percentile(dev, 50)),
        "p99_ms": float(np.percentile(dev, 99)),
        "max_ms": float(dev.max()),
        "period_p50_ms": float(np.percentile(periods, 50) * 1e3),
        "ticks": int(periods.size),
    }


def _start_load(args: argparse.Namespace, device: torch.device) -> tuple[Any, str, Any]:
    """The inference load ``args`` ask for (None for none), what it is, and the child process it runs in
    when ``--inference process`` (None otherwise; the caller closes it)."""
    if args.load == "none":
        return None, "none", None
    if args.inference == "process":
        from farm_core.control.inference_process import ProcessChunkPolicy

        progress("bench control: starting the inference process")
        child = ProcessChunkPolicy(_SyncedLoad, args.load, str(device), args.fast, threads=max(1, int(args.threads)))
        return child, f"{args.load} load in a child process ({child.description})", child
    load = _SyncedLoad(args.load, str(device), args.fast)
    return load, load.description, None


def _warmed_up(load: Any, scripted: GoToPolicy, T0: np.ndarray) -> _LoadedPolicy:
    """``scripted`` with ``load`` run on every chunk, after one warm-up prediction (not timed) on a zero
    observation at the start pose ``T0``."""
    loaded = _LoadedPolicy(load, scripted)
    progress("bench control: warming up the inference load")
    obs = {
        k: np.zeros((2, *s.shape), dtype=np.uint8 if s.kind == "image" else np.float32)
        for k, s in variant_schema(VARIANT).features.items()
        if k != ACTION
    }
    obs[STATE][:, 2:5] = T0[:3, 3]
    loaded.predict_chunk(obs)
    loaded.times_s.clear()
    return loaded


def _summary(res: RunResult, inference_s: np.ndarray) -> dict[str, Any]:
    """The control loop's figures of the run ``res``: tick jitter against the target, policy jitter, actions
    and chunks, the inference times ``inference_s`` against the span of a chunk, frame-to-command latency
    and how the run ended."""
    jit = _jitter_ms(res, CONTROL_PERIOD_S)
    pol = np.abs(np.asarray(res.policy_periods_s) - 1.0 / 7.0) * 1e3
    inf = inference_s
    chunk_span_s = 16 / 7.0
    return {
        "p50_ms": jit["p50_ms"],
        "p99_ms": jit["p99_ms"],
        "max_ms": jit["max_ms"],
        "control_period_p50_ms": jit.get("period_p50_ms"),
        "control_ticks": jit["ticks"],
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": bool(jit["p99_ms"] <= TARGET_P99_MS),
        "ticks_waiting_on_inference": res.ticks_waiting_on_inference,
        "policy_ticks": res.policy_ticks,
        "policy_jitter_p99_ms": float(np.percentile(pol, 99)) if pol.size else None,
        "actions_executed": res.actions_executed,
        "actions_dropped_stale": res.actions_dropped,
        "chunks": res.chunks,
        "inference_s_p50": float(np.median(inf)) if inf.size else None,
        "inference_s_max": float(inf.max()) if inf.size else None,
        "chunk_span_s": chunk_span_s,
        "inference_keeps_up": bool(inf.size == 0 or inf.max() < chunk_span_s),
        "frame_to_command_p99_ms": float(np.percentile(np.asarray(res.control_latency_s) * 1e3, 99))
        if res.control_latency_s
        else None,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the control loop on the analytic spring model for ``args.duration`` seconds with the inference load
    ``args.load`` (after a baseline without it, when asked); returns the jitter and latency figures."""
    torch.set_num_threads(max(1, int(args.threads)))
    device = _device(args.device)
    layout = ActionLayout.for_variant(VARIANT)
    T0 = np.eye(4)
    T0[:3, 3] = (0.5, 0.0, 0.3)
    scripted = GoToPolicy(layout, T0, width_m=0.025, force_n=-4.0)
    sys.setswitchinterval(0.001)  # the control threads get the GIL back within 1 ms of waking

    baseline: dict[str, Any] | None = None
    if args.baseline_duration > 0:
        progress(f"bench control: baseline without inference load, {args.baseline_duration:.0f} s")
        baseline = _jitter_ms(_run(scripted, args.baseline_duration), CONTROL_PERIOD_S)
    load, load_desc, child = _start_load(args, device)
    loaded = _warmed_up(load, scripted, T0) if load is not None else None
    progress(f"bench control: {args.duration:.0f} s of control with load: {load_desc}")
    try:
        res = _run(loaded if loaded is not None else scripted, args.duration)
    finally:
        if child is not None:
            child.close()
    inf = np.asarray(loaded.times_s if loaded is not None else res.inference_latency_s)
    return _summary(res, inf) | {
        "load": load_desc,
        "inference": args.inference if load is not None else "none",
        "device": str(device) + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "torch_threads": torch.get_num_threads(),
        "duration_s": res.duration_s,
        "run_reason": res.reason,
        "run_error": res.error,
        "baseline_no_load": baseline,
    }
