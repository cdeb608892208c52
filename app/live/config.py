"""The live view's settings (:class:`LiveViewConfig`), shared by its parts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from app.live.colormap import ForceDisplayRanges
from app.live.scene import SceneConfig


@dataclass(frozen=True)
class LiveViewConfig:
    """Rates, sizes and limits of the live view (rates in Hz, times in s)."""

    host: str = "127.0.0.1"
    port: int = 8080
    scene_rate_hz: float = 20.0
    plot_rate_hz: float = 5.0
    #: how often the threads look for a browser while none is connected
    idle_poll_s: float = 0.5
    plot_window_s: float = 10.0
    max_sample_age_s: float = 1.0
    #: how long the image thread waits for the simulation's lock (the scene-pose source's
    #: timeout) to read body poses (skips the update after)
    world_lock_timeout_s: float = 0.005
    #: the wrist image is downscaled to this width before it is sent (the panel is narrower)
    wrist_display_width_px: int = 424
    wrist_jpeg_quality: int = 80
    tactile_jpeg_quality: int = 85
    #: every new sample updates its image stream, also when the image equals the one shown (as a video
    #: stream does; the encoded image is reused), so a stalled stream and a constant picture can be told
    #: apart and every stream runs at its sensor's rate; off, a browser decodes only what changed, which a
    #: 2-core machine with software WebGL needs for the dashboard with the view embedded
    #: (``FARM_LIVE_RESEND_UNCHANGED=false``; the suite's browser tests run so)
    resend_unchanged: bool = True
    #: nice increment of the view's own threads (images, force, FEATS runs), so that on busy cores the
    #: rig's simulation and a recorder come first; 0 by default: on the 2-core machine, 5 raised the
    #: simulated tactile rate by ~0.7 Hz but cost the force streams ~1 fps and ~15 ms p95 (bench stream)
    thread_nice: int = 0
    #: send a sample's images to the browsers at once instead of in viser's next message window (which
    #: waits up to 1/60 s after the last one went out): less latency from capture, and fewer images
    #: replaced by the next one before they went out
    flush_images: bool = True
    force_ranges: ForceDisplayRanges = field(default_factory=ForceDisplayRanges)
    #: FEATS weights for the force estimate (None: the shipped sim-trained ones, see default_feats_weights)
    feats_weights: Path | None = None
    #: load the FEATS pipeline at all (False: always show the simulator's ground truth)
    use_feats: bool = True
    #: CPU threads of the view's FEATS estimator (None: farm_core.force.estimator.default_threads())
    feats_threads: int | None = None
    #: torch device of the view's FEATS estimator (``Settings.feats_device``; None: farm_core's default,
    #: see farm_core.force.estimator.feats_device)
    feats_device: str | None = None
    #: tactile frames estimated at once (each worker takes the newest frame when it is free; the estimator
    #: runs as many at once as it was built for, see default_parallel_frames); 1 by default: on the 2-core
    #: machine two workers took the simulation's core without delivering more force images (bench stream)
    feats_workers: int = 1
    #: how long a tactile frame may wait for a free FEATS worker before a newer frame takes its place, while
    #: the workers keep up on average (else only the newest frame waits): a little over one 25 Hz period, so
    #: that one estimate that took up to two periods on a busy core is caught up by the next ones instead
    #: of costing a frame
    feats_max_wait_s: float = 0.05
    weights_poll_s: float = 10.0
    #: hand control: nudge step of the buttons, slider ranges
    nudge_step_m: float = 0.005
    width_slider_max_mm: float = 90.0
    force_slider_min_n: float = -20.0
    #: initial viewpoint of the 3D scene (world frame, z up)
    camera_position_m: tuple[float, float, float] = (0.78, -0.42, 0.42)
    camera_look_at_m: tuple[float, float, float] = (0.45, 0.0, 0.16)
    camera_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    scene: SceneConfig = field(default_factory=SceneConfig)
