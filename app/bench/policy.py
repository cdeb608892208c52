"""Diffusion-policy speed at the paper configuration (farm variant: two 96x96 image inputs): chunk latency at
batch 1 with DDIM 10, training step time at batch 8 and 64, parameter count; optionally LeRobot's
DiffusionPolicy configured identically (``--peer-python``), measured interleaved with ours (ours, peer, ours,
peer, ...) so both see the same machine load.

Keys: ``chunk_ms`` (median, the ``--precision`` fast path), ``chunk_max_abs_diff`` (largest action
difference vs the plain fp32 reference for the same initial noise, raw action units),
``chunk_ms_reference`` (plain fp32 modules), ``modes`` (every fast precision with its time and difference),
``train_step_s_b8``, ``train_step_s_b64`` (median seconds of one full optimisation step: forward,
backward, clipping, AdamW, EMA; ``_bf16``: the same under bf16 autocast), ``params``; ``cuda`` the same on
a GPU when present; ``peer`` LeRobot's figures and ``ratio_chunk`` / ``ratio_train_b8`` (ours / peer's).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from farm_core.errors import ConfigurationError
from farm_core.policy.config import PRESETS

#: LeRobot peer, run by ``--peer-python`` with a JSON argument: prints ``@@{json}`` lines; answers the
#: commands ``{"cmd": "chunk"}`` and ``{"cmd": "train", "batch": B}`` read one per line from stdin
PEER_SCRIPT = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import torch
a = json.loads(sys.argv[1])
torch.set_num_threads(a["threads"])
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
images = a["images"]
feats = {n: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96)) for n in images}
feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(a["state_dim"],))
out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(a["action_dim"],))}
cfg = DiffusionConfig(input_features=feats, output_features=out, n_obs_steps=2, horizon=32, n_action_steps=16,
    crop_shape=(84, 84), use_separate_rgb_encoder_per_camera=True, pretrained_backbone_weights=None,
    noise_scheduler_type="DDIM", num_inference_steps=10, device=a["device"])
stats = {n: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.29)} for n in images}
for n, d in (("observation.state", a["state_dim"]), ("action", a["action_dim"])):
    stats[n] = {"min": -torch.ones(d), "max": torch.ones(d), "mean": torch.zeros(d), "std": torch.ones(d)}
dev = torch.device(a["device"])
policy = DiffusionPolicy(cfg, dataset_stats=stats).to(dev)
def sync():
    if dev.type == "cuda":
        torch.cuda.synchronize()
def say(d):
    sys.stdout.write("@@" + json.dumps(d) + "\n"); sys.stdout.flush()
obs = {n: torch.rand(1, 3, 96, 96, device=dev) for n in images}
obs["observation.state"] = torch.rand(1, a["state_dim"], device=dev)
opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
batches = {}
def chunk():
    policy.eval()
    with torch.inference_mode():
        policy.reset(); sync(); t = time.perf_counter(); policy.select_action(dict(obs)); sync()
    return (time.perf_counter() - t) * 1e3
def train(b):
    if b not in batches:
        batch = {n: torch.rand(b, 2, 3, 96, 96, device=dev) for n in images}
        batch["observation.state"] = torch.rand(b, 2, a["state_dim"], device=dev)
        batch["action"] = torch.rand(b, 32, a["action_dim"], device=dev)
        batch["action_is_pad"] = torch.zeros(b, 32, dtype=torch.bool, device=dev)
        batches[b] = batch
    policy.train(); sync(); t = time.perf_counter()
    loss, _ = policy.forward(batches[b])
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0, error_if_nonfinite=False)
    opt.step(); opt.zero_grad(); sync()
    return time.perf_counter() - t
say({"params": sum(p.numel() for p in policy.diffusion.parameters())})
for line in sys.stdin:
    c = json.loads(line)
    if c["cmd"] == "chunk":
        say({"ms": chunk()})
    elif c["cmd"] == "train":
        say({"s": train(c["batch"])})
    else:
        break
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--peer-python", default=None, help="a Python with lerobot installed: measure its policy too")
    parser.add_argument("--precision", default="fp16", choices=("fp32", "fp16", "int8", "bf16"), help="fast path")
    parser.add_argument("--modes", default="fp32,fp16,int8", help="comma list of fast precisions to report")
    parser.add_argument("--chunk-repeats", type=int, default=3, help="timed chunks per configuration")
    parser.add_argument("--train-repeats", type=int, default=2, help="timed training steps per batch size")
    parser.add_argument("--train-batches", default="8,64", help="comma list of training batch sizes ('' = none)")
    parser.add_argument(
        "--bf16-batches",
        default="auto",
        help="batch sizes also timed with bf16 autocast training (auto: 8 where the CPU or GPU computes bf16 "
        "natively, none on a CPU that emulates it, where it is ~40x slower and takes minutes)",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--variant", default="farm", help="policy variant (farm: two image inputs)")
    parser.add_argument("--preset", default="paper", choices=PRESETS, help="network size")
    parser.add_argument(
        "--against",
        default=None,
        choices=PRESETS,
        help="a second preset measured in the same run (e.g. --preset cpu --against paper): its figures under "
        "'against' and ours over its as ratios",
    )
    parser.add_argument("--no-cuda", action="store_true", help="skip the GPU measurement even when one is present")


class _Peer:
    """The LeRobot policy in its own Python, driven line by line (see :data:`PEER_SCRIPT`)."""

    def __init__(self, python: str, payload: dict[str, Any]) -> None:
        found = shutil.which(python)
        if found is None:
            raise ConfigurationError(
                f"--peer-python '{python}' is not an executable Python (make lerobot-env creates .venv-lerobot)"
            )
        python = str(Path(found).absolute())  # the peer runs from '/': a relative path would not resolve there
        self.python = python
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        self._err: IO[str] = tempfile.TemporaryFile("w+")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [python, "-c", PEER_SCRIPT, json.dumps(payload)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            env=env,
            cwd="/",
        )
        self.info = self._read()

    def _read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("@@"):
                reply: dict[str, Any] = json.loads(line[2:])
                return reply
        self._err.seek(0)
        raise ConfigurationError(
            f"the peer Python {self.python} failed (is lerobot installed there?): {self._err.read()[-800:]}"
        )

    def ask(self, **cmd: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ConfigurationError, BrokenPipeError):
                self.ask(cmd="quit")
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._err.close()

    def version(self) -> str:
        out = subprocess.run(
            [self.python, "-c", "import importlib.metadata as m; print(m.version('lerobot'))"],
            capture_output=True,
            text=True,
            check=False,
        )
        return out.stdout.strip()


def _timed(fn: Callable[[], Any], sync: Callable[[], None]) -> float:
    sync()
    t = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - t


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def _measure_chunks(
    args: argparse.Namespace,
    device: torch.device,
    peer: _Peer | None,
    pcfg: Any,
    ds: Any,
    peer_res: dict[str, Any],
    sync: Callable[[], None],
) -> dict[str, Any]:
    from farm_core.policy.diffusion import DiffusionPolicy
    from farm_core.policy.fast import FastSampler
    from farm_core.policy.relative import policy_stats

    torch.manual_seed(0)
    policy = DiffusionPolicy(pcfg, policy_stats(pcfg, ds)).to(device).eval()
    res: dict[str, Any] = {
        "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
        "params": policy.num_parameters(),
        "config": {
            "preset": args.preset,
            "variant": args.variant,
            "images": list(pcfg.image_features),
            "batch": 1,
            "inference": f"{pcfg.inference_scheduler} {pcfg.num_inference_steps}",
            "horizon": pcfg.horizon,
            "n_action_steps": pcfg.n_action_steps,
        },
    }
    rng = np.random.default_rng(0)
    obs: dict[str, Any] = {n: rng.integers(0, 256, (2, 96, 96, 3), dtype=np.uint8) for n in pcfg.image_features}
    obs["observation.state"] = rng.uniform(-1, 1, (2, pcfg.state_dim)).astype(np.float32)
    noise = torch.randn((1, pcfg.horizon, pcfg.action_dim), generator=torch.Generator().manual_seed(1234))
    repeats = max(1, args.chunk_repeats)

    def chunk() -> Any:
        return policy.predict_chunk(obs, noise=noise)

    reference = chunk()
    res["chunk_ms_reference"] = _median([_timed(chunk, sync) * 1e3 for _ in range(repeats)])
    modes = [m for m in args.modes.split(",") if m]
    if args.precision not in modes:
        modes.append(args.precision)
    res["modes"] = {}
    for mode in [m for m in modes if m != args.precision] + [args.precision]:
        policy.set_fast_inference(FastSampler(policy, mode))
        actions = chunk()  # also the warm-up
        times, peer_times = [], []
        for _ in range(repeats):
            times.append(_timed(chunk, sync) * 1e3)
            if peer is not None and mode == args.precision:
                peer_times.append(float(peer.ask(cmd="chunk")["ms"]))
        res["modes"][mode] = {"chunk_ms": _median(times), "max_abs_diff": float(np.abs(actions - reference).max())}
        if peer_times:
            peer_res["chunk_ms"] = _median(peer_times)
    policy.set_fast_inference(None)
    res["precision"] = args.precision
    res["chunk_ms"] = res["modes"][args.precision]["chunk_ms"]
    res["chunk_max_abs_diff"] = res["modes"][args.precision]["max_abs_diff"]
    res["action_abs_max"] = float(np.abs(reference).max())
    return res


def _measure(args: argparse.Namespace, device: torch.device, peer: _Peer | None) -> dict[str, Any]:
    """Our figures on ``device``; with ``peer``, the peer's too, each ours/peer pair timed back to back."""
    from farm_core.policy.config import policy_config_from_features, train_config_for_preset
    from farm_core.policy.data import TensorWindowDataset
    from farm_core.policy.train import Trainer

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    ds = TensorWindowDataset(args.variant, n_samples=8)
    pcfg = policy_config_from_features(args.variant, ds.features, args.preset)
    peer_res: dict[str, Any] = dict(peer.info) if peer is not None else {}
    res = _measure_chunks(args, device, peer, pcfg, ds, peer_res, sync)

    batches = [int(x) for x in args.train_batches.split(",") if x]
    bf16_spec = args.bf16_batches
    if bf16_spec == "auto":
        native = device.type == "cuda" or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        bf16_spec = "8" if native else ""
    bf16 = {int(x) for x in bf16_spec.split(",") if x}
    if batches:
        tcfg = train_config_for_preset(args.preset, log_every=10**6, save_every=10**6)
        scratch = tempfile.TemporaryDirectory(prefix="farm-bench-policy-")
        trainer = Trainer(pcfg, tcfg, ds, scratch.name, device=device, resume=False)
        for b in batches:
            batch = {k: v.to(device) for k, v in ds.batch(b).items()}
            if peer is not None:
                peer.ask(cmd="train", batch=b)  # warm-up
            trainer.train_step(batch)
            ours, ours_bf16, theirs = [], [], []
            for _ in range(max(1, args.train_repeats)):
                trainer.tcfg = tcfg.model_copy(update={"mixed_precision": "no"})
                ours.append(_timed(lambda: trainer.train_step(batch), sync))  # noqa: B023
                if peer is not None:
                    theirs.append(float(peer.ask(cmd="train", batch=b)["s"]))
                if b in bf16:
                    trainer.tcfg = tcfg.model_copy(update={"mixed_precision": "bf16"})
                    ours_bf16.append(_timed(lambda: trainer.train_step(batch), sync))  # noqa: B023
            res[f"train_step_s_b{b}"] = _median(ours)
            if ours_bf16:
                res[f"train_step_s_b{b}_bf16"] = _median(ours_bf16)
            if theirs:
                peer_res[f"train_step_s_b{b}"] = _median(theirs)
        del trainer
        scratch.cleanup()
    if peer is not None:
        res["peer"] = peer_res
    return res


def _peer_payload(args: argparse.Namespace, device: str) -> dict[str, Any]:
    from farm_core.datasets.schema import ACTION_NAMES, IMAGE_FEATURES, STATE_NAMES, check_variant

    v = check_variant(args.variant)
    return {
        "threads": args.threads,
        "device": device,
        "images": list(IMAGE_FEATURES[v]),
        "state_dim": len(STATE_NAMES[v]),
        "action_dim": len(ACTION_NAMES[v]),
    }


def _with_ratios(res: dict[str, Any]) -> dict[str, Any]:
    peer = res.get("peer")
    if not peer:
        return res
    if "chunk_ms" in peer:
        res["ratio_chunk"] = res["chunk_ms"] / peer["chunk_ms"]
    for b in (8, 64):
        key = f"train_step_s_b{b}"
        if key in res and key in peer:
            res[f"ratio_train_b{b}"] = res[key] / peer[key]
            if f"{key}_bf16" in res:
                res[f"ratio_train_b{b}_bf16"] = res[f"{key}_bf16"] / peer[key]
    return res


def _against(args: argparse.Namespace, device: torch.device, res: dict[str, Any]) -> dict[str, Any]:
    """``res`` with the ``--against`` preset's figures (same machine, same run, no peer) and the ratios."""
    other = _measure(argparse.Namespace(**{**vars(args), "preset": args.against}), device, None)
    other["preset"] = args.against
    res["against"] = other
    if "chunk_ms" in other:
        res["against_ratio_chunk"] = res["chunk_ms"] / other["chunk_ms"]
    for key in [k for k in res if k.startswith("train_step_s_b") and k in other]:
        res[f"against_ratio_{key.removeprefix('train_step_s_')}"] = res[key] / other[key]
    return res


def _run_on(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    peer = _Peer(args.peer_python, _peer_payload(args, device.type)) if args.peer_python else None
    try:
        res = _measure(args, device, peer)
        if peer is not None:
            res["peer"]["lerobot"] = peer.version()
    finally:
        if peer is not None:
            peer.close()
    res["preset"] = args.preset
    if args.against is not None:
        sys.stderr.write(f"bench policy: measuring the {args.against} preset on {device.type}\n")
        res = _against(args, device, res)
    return _with_ratios(res)


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(max(1, args.threads))
    sys.stderr.write(
        "bench policy: measuring on cpu" + (" (interleaved with the peer)\n" if args.peer_python else "\n")
    )
    result = _run_on(args, torch.device("cpu"))
    result["threads"] = args.threads
    if torch.cuda.is_available() and not args.no_cuda:
        sys.stderr.write("bench policy: measuring on cuda\n")
        result["cuda"] = _run_on(args, torch.device("cuda"))
    return result
