"""``farm eval``: roll a policy checkpoint out on a simulated task and report success rate and force matching.

``farm eval --checkpoint DIR --task T --rollouts N --seed S [--out DIR] [--demos DIR] [--json]`` loads the
checkpoint (a checkpoint folder or a ``farm train`` output folder), runs N rollouts (seeds S..S+N-1) on the
MuJoCo task faster than real time — one action per dataset step, the variant's gripper scheme (dual-mode
for farm and force-aware, width-only for tactile-aware, binary for vision-only) on the simulated XL430, the
task's automatic success detection — and prints ``success_rate``, ``ci95`` (95 % Wilson), ``w1_n``
(equal-mass Wasserstein-1 between the demonstrations' and the rollouts' normal forces, N; null with a
``w1_reason`` when there are no demonstrations) and per-rollout ``outcomes``. The demonstrations are the
dataset the checkpoint was trained on (named in its config) or ``--demos`` (a dataset or a folder of
recorded episodes). With ``--out`` it writes per-rollout traces (JSON, CSV, PNG), ``force_ecdf.png``,
``summary.json`` and ``evaluation.json``.

Two ways to step: ``--mode env`` (default) executes one action per ``TaskEnv.step`` (the environment's
gripper controller in the variant's scheme; inference pauses the simulation); ``--mode runner`` runs
:class:`farm_core.control.runner.PolicyRunner` in stepped mode on the simulated arm, gripper and GelSight
twin (the runner's own dual-mode/width/binary controller on every tactile frame, safety limits, chunks
released ``--latency`` s after their observation with stale actions dropped).

The library path is :func:`evaluate_checkpoint` (``farm reproduce`` calls it too);
:func:`run_checkpoint_episode` serves ``farm sim run --policy CHECKPOINT``.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.arguments import int_at_least, non_negative_float, positive_float, torch_device
from app.cli.output import emit, progress
from farm_core.datasets.schema import Variant
from farm_core.errors import ConfigurationError, FarmError
from farm_core.eval.experiment import (
    TASKS,
    DemoContext,
    EvaluationResult,
    MemoGrid,
    ObservationConfig,
    PolicyObservationAdapter,
    VariantActionEnv,
    checkpoint_info,
    demo_context,
    evaluate_policy,
    evaluation_result,
    rollout_config_for,
)
from farm_core.eval.records import RolloutRecord
from farm_core.eval.rollouts import default_force

log = logging.getLogger(__name__)

#: gripper controller scheme of the environment per variant (vision-only's binary goals arrive as widths)
ENV_SCHEME: dict[str, str] = {"farm": "dual", "force-aware": "dual", "tactile-aware": "width", "vision-only": "width"}


def register(sub: Any) -> None:
    p = sub.add_parser("eval", help="evaluate a policy checkpoint on a simulated task")
    p.add_argument("--checkpoint", required=True, type=Path, help="checkpoint folder or `farm train` output folder")
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--rollouts", type=int_at_least(1), default=20, help="number of rollouts")
    p.add_argument("--seed", type=int, default=0, help="seed of the first rollout (then +1 each)")
    p.add_argument("--out", type=Path, default=None, help="folder for traces, plots and summary.json")
    p.add_argument("--demos", type=Path, default=None, help="demonstrations when the checkpoint names no dataset")
    p.add_argument(
        "--max-seconds", type=positive_float, default=None, help="cut rollouts after this much simulated time"
    )
    p.add_argument(
        "--device", type=torch_device, default=None, help="torch device for the policy (default: cuda if available)"
    )
    p.add_argument("--force-source", choices=("gt", "feats"), default=None, help="override the dataset's force source")
    p.add_argument("--width-source", choices=("aruco", "gripper"), default=None, help="override the width source")
    p.add_argument(
        "--mode",
        choices=("env", "runner"),
        default="env",
        help="env: one action per task-environment step; runner: the policy runner in stepped mode",
    )
    p.add_argument(
        "--latency", type=non_negative_float, default=0.0, help="runner mode: simulated inference latency (s)"
    )
    p.add_argument("--threads", type=int_at_least(1), default=None, help="torch CPU threads (default: torch's own)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


class SimEvalEnv:
    """A ``sim.tasks.env.TaskEnv`` whose observations carry what the policy's adapter needs.

    Adds ``tactile_image`` (the tactile renderer on the pad's contact, as the recording rig's GelSight twin
    produces it) when ``tactile_image`` is set, and re-renders ``image`` at ``camera_size`` (width, height)
    when the environment renders another size. Keeps the last ``info`` (``last_info``).
    """

    def __init__(self, env: Any, tactile_image: bool, camera_size: tuple[int, int] | None = None) -> None:
        self.env = env
        self.camera_size = camera_size
        self.renderer: Any = None
        self.last_info: dict[str, Any] = {}
        if tactile_image:
            from sim.rig import default_tactile_renderer

            self.renderer = default_tactile_renderer()
            if self.renderer is None:
                raise ConfigurationError("this policy needs tactile images but the simulator has no tactile renderer")

    def _augment(self, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        self.last_info = info
        if self.renderer is not None:
            obs["tactile_image"] = np.asarray(self.renderer(self.env.world.gel_contact()), dtype=np.uint8)
        if self.camera_size is not None:
            w, h = self.camera_size
            img = obs.get("image")
            if img is None or tuple(np.shape(img)[:2]) != (h, w):
                obs["image"] = self.env.render_wrist(w, h)
        return obs

    def reset(self, *, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return self._augment(obs, info), info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._augment(obs, info), reward, terminated, truncated, info

    def close(self) -> None:
        self.env.close()


def _rollout_force_estimator() -> dict[str, Any]:
    """The provenance of the estimator :func:`_feats_grid_fn` uses (the process's shared one)."""
    from farm_core.force.pipeline import TactileForcePipeline

    return dict(TactileForcePipeline().estimator.provenance())


#: the estimator mismatches already logged by this process
_WARNED: set[str] = set()


def _feats_grid_fn(recorded: Mapping[str, Any] | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Tactile image -> FEATS grid for the rollouts; warns when ``recorded`` (the demonstrations' force
    estimator, :attr:`DemoContext.force_estimator`) names other weights."""
    from farm_core.devices.samples import TactileFrame
    from farm_core.eval.experiment import force_estimator_mismatch

    try:
        from farm_core.force.pipeline import TactileForcePipeline

        pipe = TactileForcePipeline()
    except (ImportError, OSError, FarmError) as err:
        raise ConfigurationError(
            f"the dataset's force came from FEATS but the estimator is unavailable ({err}): install its weights or "
            "pass --force-source gt"
        ) from err
    mismatch = force_estimator_mismatch(recorded, pipe.estimator.provenance())
    if mismatch is not None and mismatch not in _WARNED:  # once, not at every episode of a run
        _WARNED.add(mismatch)
        log.warning("%s", mismatch)

    def grid(image: np.ndarray) -> np.ndarray:
        return np.asarray(pipe(TactileFrame(t_ns=0, image=image)).estimate.grid_n, dtype=np.float64)

    return grid


def make_env_factory(
    task: str, variant: Variant, obs_cfg: ObservationConfig, dt_s: float, tactile_image: bool | None = None
) -> tuple[Callable[[], Any], dict[str, Any]]:
    """An environment factory for ``task`` as a ``variant`` policy sees it, and the ArUco configuration
    of its wrist camera (``"aruco"``) and the gripper's width limits (``"width_limits_m"``).
    ``tactile_image``: render tactile images (default: when the observation needs them)."""
    from app.cli.commands.record import find_task_and_expert
    from sim.tasks.env import EnvConfig, TaskEnv

    task_cls, _ = find_task_and_expert(task)
    w, h = obs_cfg.camera_size
    env_cfg = EnvConfig(
        control_period_s=dt_s,
        image_size=(w, h),
        render_images=True,
        tactile_grid=obs_cfg.needs_grid and obs_cfg.force_source == "gt",
        scheme=ENV_SCHEME[variant],  # type: ignore[arg-type]
    )
    facts: dict[str, Any] = {}
    with_tactile = obs_cfg.needs_tactile_image if tactile_image is None else tactile_image

    def factory() -> Any:
        env = TaskEnv(task_cls(), env_cfg)
        wm = env.gripper.width_map
        ctrl = env.config.controller
        closed = wm.min_width_m if ctrl.closed_width_m is None else ctrl.closed_width_m
        opened = wm.max_width_m if ctrl.open_width_m is None else ctrl.open_width_m
        facts["width_limits_m"] = (closed, opened)
        return VariantActionEnv(SimEvalEnv(env, with_tactile), variant, closed, opened, ctrl.binary_threshold)

    probe = factory()
    facts["aruco"] = probe.env.env.world.aruco_width_config(w, h)
    probe.close()
    return factory, facts


def evaluate_checkpoint(
    checkpoint: str | Path,
    task: str,
    rollouts: int,
    seed: int,
    out: str | Path | None = None,
    demos: str | Path | None = None,
    max_duration_s: float | None = None,
    device: str | None = None,
    force_source: str | None = None,
    width_source: str | None = None,
    plots: bool = True,
    on_rollout: Callable[[RolloutRecord], None] | None = None,
    mode: str = "env",
    latency_s: float = 0.0,
) -> EvaluationResult:
    """``farm eval``'s library path (see the module docstring).

    ``mode``: ``"env"`` steps the task environment one action per dataset step (its own gripper
    controller in the variant's scheme); ``"runner"`` runs the policy runner in stepped mode
    (:func:`run_runner_rollouts`, chunks released ``latency_s`` after their observation)."""
    import torch

    from farm_core.eval.experiment import preload_policy_stack
    from farm_core.policy.checkpoint import load_policy

    preload_policy_stack()  # before the simulator renders (see its docstring)

    if task not in TASKS:
        raise ConfigurationError(f"unknown task '{task}' (expected one of {', '.join(TASKS)})")
    if rollouts < 1:
        raise ConfigurationError("--rollouts must be >= 1")
    if mode not in ("env", "runner"):
        raise ConfigurationError(f"unknown evaluation mode '{mode}' (expected 'env' or 'runner')")
    info = checkpoint_info(checkpoint)
    demo_src: Path | None = Path(demos) if demos is not None else info.dataset
    ctx: DemoContext = demo_context(demo_src)
    if ctx.task is not None and ctx.task != task:
        log.warning("the demonstrations are of task '%s', evaluating on '%s'", ctx.task, task)
    obs_cfg = ObservationConfig(
        variant=info.variant,
        force_source=force_source or ctx.force_source,  # type: ignore[arg-type]
        width_source=width_source or ctx.width_source,  # type: ignore[arg-type]
        gripper_closed_below_m=ctx.gripper_closed_below_m,
        camera_size=ctx.camera_size,
    )
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    policy = load_policy(info.path, device=dev)
    # demonstrations measured with FEATS: the rollouts' forces are FEATS estimates too (one pass per frame)
    feats = MemoGrid(_feats_grid_fn(ctx.force_estimator)) if obs_cfg.force_source == "feats" else None
    factory, facts = make_env_factory(
        task, info.variant, obs_cfg, ctx.dt_s, tactile_image=obs_cfg.needs_tactile_image or feats is not None
    )
    adapter = PolicyObservationAdapter(
        obs_cfg, aruco=facts["aruco"] if obs_cfg.width_source == "aruco" else None, feats_grid=feats
    )
    cfg = rollout_config_for(info, ctx.dt_s, max_duration_s)
    t0 = time.perf_counter()
    runner_stats: list[dict[str, Any]] = []
    if mode == "runner":
        records = run_runner_rollouts(
            task,
            policy,
            info,
            adapter,
            rollouts,
            seed,
            ctx.dt_s,
            max_duration_s,
            latency_s,
            feats,
            on_rollout,
            runner_stats,
        )
        result = evaluation_result(
            records, task=task, variant=info.variant, seed=seed, demos=ctx, out_dir=out, plots=plots
        )
    else:
        result = evaluate_policy(
            factory,
            policy,
            task=task,
            variant=info.variant,
            n=rollouts,
            seed=seed,
            obs_fn=adapter,
            rollout_config=cfg,
            demos=ctx,
            force_fn=feats.force_fn if feats is not None else default_force,
            out_dir=out,
            plots=plots,
            progress=on_rollout,
        )
    result.extra.update(
        {
            "checkpoint": str(info.path),
            "checkpoint_step": info.step,
            "demos": str(ctx.source) if ctx.source is not None else None,
            "n_demos": len(ctx.forces),
            "device": dev,
            "dt_s": ctx.dt_s,
            "observation": obs_cfg.to_dict(),
            "mode": mode,
            **({"runner": runner_stats} if mode == "runner" else {}),
            "rollout_force": "feats" if feats is not None else "pad (ground truth)",
            # which estimator made the demonstrations' force, and which the rollouts' (when FEATS)
            "demos_force_estimator": ctx.force_estimator,
            "rollout_force_estimator": _rollout_force_estimator() if feats is not None else None,
            "aruco_misses": adapter.aruco_misses,
            "wall_s": round(time.perf_counter() - t0, 3),
        }
    )
    if out is not None:
        from farm_core.eval.experiment import write_json

        write_json(Path(out) / "evaluation.json", result.to_dict())
    return result


#: files in an ``--out`` folder that say it holds an earlier evaluation, which ``farm eval`` does not overwrite
EVALUATION_FILES = ("summary.json", "evaluation.json")


def run(args: argparse.Namespace) -> int:
    if args.out is not None:
        earlier = [n for n in EVALUATION_FILES if (Path(args.out) / n).exists()]
        if earlier:
            raise ConfigurationError(
                f"--out {args.out} holds an earlier evaluation ({', '.join(earlier)}): "
                "choose another --out, or move that one away first"
            )
    if args.threads is not None:
        import torch

        torch.set_num_threads(max(1, args.threads))

    def show(rec: RolloutRecord) -> None:
        outcome = "success" if rec.success else f"failure ({rec.failure})"
        progress(
            f"rollout {rec.index + 1}/{args.rollouts} seed {rec.seed}: {outcome}, {rec.steps} steps, "
            f"{rec.duration_s:.1f} s sim in {rec.wall_s:.1f} s, peak {rec.peak_force_n:.2f} N"
        )

    result = evaluate_checkpoint(
        args.checkpoint,
        args.task,
        args.rollouts,
        args.seed,
        out=args.out,
        demos=args.demos,
        max_duration_s=args.max_seconds,
        device=args.device,
        force_source=args.force_source,
        width_source=args.width_source,
        plots=not args.no_plots,
        on_rollout=show,
        mode=args.mode,
        latency_s=args.latency,
    )
    emit(result.to_dict(), args.json)
    return 0


# -- the policy runner in stepped mode -------------------------------------------------------------------
def run_runner_rollouts(
    task: str,
    policy: Any,
    info: Any,
    adapter: PolicyObservationAdapter,
    n: int,
    seed: int,
    dt_s: float,
    max_duration_s: float | None,
    latency_s: float = 0.0,
    feats: MemoGrid | None = None,
    on_rollout: Callable[[RolloutRecord], None] | None = None,
    stats: list[dict[str, Any]] | None = None,
) -> list[RolloutRecord]:
    """``n`` rollouts through :class:`farm_core.control.runner.PolicyRunner` in stepped mode.

    The simulated arm (``sim.devices.SimArm``), the task's gripper and a GelSight twin form the rig; the
    runner ticks once per dataset step (``1 / dt_s``), runs the variant's gripper scheme on every tactile
    frame (dual-mode, width-only or binary), limits the arm with :class:`~farm_core.control.safety.SafetyLimits`,
    and releases each chunk ``latency_s`` of simulation time after its observation (actions already due are
    dropped). Observations come from ``adapter`` on the wrist frame rendered at each tick and the newest
    tactile frame; the task's automatic success detection ends a rollout, as does the flange
    torque limit (``safety_stop``) or the time limit (``timeout``). ``stats`` receives the runner's
    statistics per rollout (ticks, chunks, actions executed and dropped, gripper steps, safety clamps).
    """
    from app.cli.commands.record import find_task_and_expert
    from farm_core.control.rotation import pose9_from_matrix
    from farm_core.control.runner import (
        ActionLayout,
        ForceEstimate,
        PolicyRunner,
        RigSnapshot,
        RunnerConfig,
        ground_truth_force,
    )
    from farm_core.devices.samples import TactileFrame
    from farm_core.eval.records import RolloutRecord, peak_force
    from farm_core.rig.rig import Rig
    from sim.devices import SimArm, SimTactile
    from sim.rig import default_tactile_renderer
    from sim.tasks.base import Outcome
    from sim.tasks.env import EnvConfig, TaskEnv

    task_cls, _ = find_task_and_expert(task)
    env = TaskEnv(task_cls(), EnvConfig(render_images=False, tactile_grid=False, control_period_s=dt_s))
    world = env.world
    obs_cfg = adapter.config
    w, h = obs_cfg.camera_size
    renderer = default_tactile_renderer() if (obs_cfg.needs_tactile_image or feats is not None) else None
    layout = ActionLayout.for_variant(info.variant)
    limit_s = float(env.task.config.max_duration_s)
    if max_duration_s is not None:
        limit_s = min(limit_s, max_duration_s)

    def estimate(frame: TactileFrame) -> ForceEstimate:
        if feats is None or frame.image is None:
            return ground_truth_force(frame)
        grid = np.asarray(feats(frame.image), dtype=np.float64)
        return ForceEstimate(frame.t_ns, float(grid[2].sum()), grid)

    records: list[RolloutRecord] = []
    try:
        for i in range(n):
            wall0 = time.perf_counter()
            env.reset(seed=seed + i)
            policy.reset()
            adapter.reset()
            tactile = SimTactile(f"{task}.eval.tactile", world, renderer=renderer)
            arm = SimArm(f"{task}.eval.arm", world)
            rig = Rig(name="sim-eval", clock=world, tactile=tactile, gripper=env.gripper, arm=arm, is_sim=True)
            rig.connect()
            t_s: list[float] = []
            f_n: list[float] = []
            decided: list[Outcome] = []

            def observe(snapshot: RigSnapshot) -> dict[str, np.ndarray]:
                frame = snapshot.tactile
                grid = frame.grid_gt_n if frame is not None and frame.grid_gt_n is not None else None
                obs: dict[str, Any] = {
                    "image": world.render_wrist(w, h),
                    "pose": pose9_from_matrix(snapshot.T_policy_body),
                    "width_m": world.finger_gap_m(),
                    "tactile_grid": grid if grid is not None else world.gel_contact().grid_n,
                    "tactile_image": frame.image if frame is not None else None,
                    "t_ns": snapshot.t_ns,
                }
                if obs["tactile_image"] is None and renderer is not None:
                    obs["tactile_image"] = renderer(world.gel_contact())
                return adapter(obs)

            def done(
                snap: RigSnapshot,
                t_s: list[float] = t_s,
                f_n: list[float] = f_n,
                decided: list[Outcome] = decided,
            ) -> bool:
                force = snap.force.normal_n if snap.force is not None else float(world.pad_force_n()[2])
                t_s.append(world.time_s)
                f_n.append(force)
                limit = env.task.config.ee_torque_limit_nm
                if limit > 0 and env.flange_torque_nm() > limit:
                    decided.append(Outcome(False, "safety_stop", "end-effector torque limit"))
                    return True
                outcome = env.task.check(world.model, world.data)
                if outcome is not None:
                    decided.append(outcome)
                    return True
                return False

            runner = PolicyRunner(
                rig,
                policy,
                layout,
                observe,
                force_estimator=estimate,
                config=RunnerConfig(
                    policy_rate_hz=1.0 / dt_s,
                    action_dt_s=dt_s,
                    n_action_steps=info.n_action_steps,
                    n_obs_steps=info.n_obs_steps,
                    simulated_inference_latency_s=latency_s,
                    max_duration_s=limit_s,
                ),
                done=done,
            )
            try:
                result = runner.run_stepped(world.step_for)
            finally:
                tactile.disconnect()
                arm.disconnect()
            if decided:
                outcome = decided[-1]
                success, failure = outcome.success, outcome.failure
            elif result.reason in ("safety", "error"):
                success, failure = False, f"safety: {result.error}"
            elif world.time_s >= env.task.config.max_duration_s - 1e-9:
                to = env.task.timeout_outcome(world.model, world.data)
                success, failure = to.success, to.failure
            else:
                success, failure = False, "timeout"
            rec = RolloutRecord(
                index=i,
                seed=seed + i,
                success=bool(success),
                failure=None if success else str(failure),
                steps=result.policy_ticks,
                duration_s=world.time_s,
                wall_s=time.perf_counter() - wall0,
                peak_force_n=peak_force(f_n),
                terminated=bool(decided),
                truncated=not decided,
                force_t_s=t_s,
                force_n=f_n,
            )
            records.append(rec)
            if stats is not None:
                stats.append(
                    {
                        "reason": result.reason,
                        "policy_ticks": result.policy_ticks,
                        "chunks": result.chunks,
                        "actions_executed": result.actions_executed,
                        "actions_dropped": result.actions_dropped,
                        "control_steps": result.control_steps,
                        "safety_clamps": result.safety_clamps,
                    }
                )
            if on_rollout is not None:
                on_rollout(rec)
    finally:
        env.close()
    return records


# -- `farm sim run --policy CHECKPOINT` ------------------------------------------------------------------
_POLICIES: dict[str, tuple[Any, Any, DemoContext]] = {}


def _cached_policy(checkpoint: str | Path) -> tuple[Any, Any, DemoContext]:
    """(policy, checkpoint info, demo context) of a checkpoint, loaded once per process."""
    import torch

    from farm_core.eval.experiment import preload_policy_stack
    from farm_core.policy.checkpoint import load_policy

    info = checkpoint_info(checkpoint)
    key = str(info.path.resolve())
    if key not in _POLICIES:
        preload_policy_stack()
        dev = "cuda" if torch.cuda.is_available() else "cpu"
        _POLICIES[key] = (load_policy(info.path, device=dev), info, demo_context(info.dataset))
    return _POLICIES[key]


def run_checkpoint_episode(env: Any, checkpoint: str | Path, seed: int) -> dict[str, Any]:
    """One rollout of a checkpoint on a given ``TaskEnv`` (``farm sim run --policy CHECKPOINT``).

    The environment's wrist camera is re-rendered at the recording's size, the tactile image added when
    the variant needs it, and its gripper controller switched to the variant's scheme for the episode.
    Returns the final ``info`` with ``success``, ``failure``, ``duration_s``, ``steps`` and
    ``peak_force_n`` (the environment's, a magnitude).
    """
    from farm_core.eval.rollouts import run_rollout

    policy, info, ctx = _cached_policy(checkpoint)
    period = float(env.config.control_period_s)
    if abs(period - ctx.dt_s) > 1e-9:
        raise ConfigurationError(
            f"the environment steps {period} s but the policy was trained on {ctx.dt_s} s steps: create the "
            f"TaskEnv with EnvConfig(control_period_s={ctx.dt_s})"
        )
    obs_cfg = ObservationConfig(
        variant=info.variant,
        force_source=ctx.force_source,
        width_source=ctx.width_source,
        gripper_closed_below_m=ctx.gripper_closed_below_m,
        camera_size=ctx.camera_size,
    )
    if obs_cfg.needs_grid and obs_cfg.force_source == "gt" and not env.config.tactile_grid:
        raise ConfigurationError(
            "this policy needs the force grid: create the TaskEnv with EnvConfig(tactile_grid=True)"
        )
    w, h = obs_cfg.camera_size
    adapter = PolicyObservationAdapter(
        obs_cfg,
        aruco=env.world.aruco_width_config(w, h) if obs_cfg.width_source == "aruco" else None,
        feats_grid=_feats_grid_fn(ctx.force_estimator)
        if obs_cfg.needs_grid and obs_cfg.force_source == "feats"
        else None,
    )
    wm = env.gripper.width_map
    ctrl = env.controller
    closed = wm.min_width_m if ctrl.config.closed_width_m is None else ctrl.config.closed_width_m
    opened = wm.max_width_m if ctrl.config.open_width_m is None else ctrl.config.open_width_m
    sim_env = SimEvalEnv(env, obs_cfg.needs_tactile_image, camera_size=(w, h))
    wrapped = VariantActionEnv(sim_env, info.variant, closed, opened, ctrl.config.binary_threshold)
    scheme = ctrl.scheme
    ctrl.scheme = ENV_SCHEME[info.variant]
    try:
        rec = run_rollout(wrapped, policy, seed, config=rollout_config_for(info, ctx.dt_s, None), obs_fn=adapter)
    finally:
        ctrl.scheme = scheme
    out = dict(sim_env.last_info)
    out.update(
        {
            "success": rec.success,
            "failure": rec.failure,
            "duration_s": rec.duration_s,
            "steps": rec.steps,
            "peak_force_n": float(out.get("peak_force_n", -rec.peak_force_n)),
        }
    )
    return out
