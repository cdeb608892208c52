"""Start the emulated rig's emulators for a command (``farm serve``, ``farm doctor``) and find what they play.

The emulators themselves are :class:`farm_core.rig.emulated.EmulatedHardware`. This module supplies what
the rig file leaves to the command: the recorded episode the sensors play (when ``[emulators] episode``
is not set, one scripted grape demonstration recorded once on the simulated rig, at the D405's 424x240
mode to keep the RealSense recording small) and the folders of the playback files and the emulators'
logs, under the data directory's ``emulated/``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from farm_core.devices.emulators.episode_playback import prepare_playback
from farm_core.errors import ConfigurationError, DeviceError
from farm_core.recording import scan_episodes
from farm_core.rig.config import RigConfig
from farm_core.rig.emulated import EmulatedHardware, emulator_settings

#: the simulated rig the default source episode is recorded on (a D405 colour mode)
SOURCE_SIM_SETTINGS = {"camera_width": 424, "camera_height": 240}
SOURCE_TASK = "grape"

Progress = Callable[[str], None]


def _quiet(_line: str) -> None:
    return None


def default_source_episode(folder: Path, progress: Progress = _quiet) -> Path:
    """A complete episode under ``folder``; records one scripted demonstration there when none is."""
    done = [m for m in scan_episodes(folder) if m.status == "complete"] if folder.is_dir() else []
    if done:
        return folder / done[0].episode_id
    from sim.recording import ExpertDemoPlan, record_expert_demos
    from sim.rig import parse_sim_settings

    progress(f"emulated rig: recording the episode its sensors play ({SOURCE_TASK}, scripted expert, once)")
    t0 = time.monotonic()
    plan = ExpertDemoPlan(task=SOURCE_TASK, episodes=1, keep_failed=True, force=False, width=False)
    summary = record_expert_demos(plan, folder, parse_sim_settings(SOURCE_SIM_SETTINGS), progress=progress)
    if not summary["episodes"]:
        raise DeviceError(f"emulated rig: recording the source episode in simulation failed: {summary}")
    progress(f"emulated rig: source episode recorded in {time.monotonic() - t0:.0f} s")
    return folder / str(summary["episodes"][0]["episode_id"])


def start_emulated_hardware(cfg: RigConfig, data_dir: Path, progress: Progress = _quiet) -> EmulatedHardware:
    """Prepare what the emulators of ``cfg`` play, start them, and return them running (stop them after)."""
    settings = emulator_settings(cfg)
    root = data_dir / "emulated"
    if settings.episode is not None:
        episode = Path(settings.episode)
        if not episode.exists():
            raise ConfigurationError(f"rig '{cfg.name}': emulators.episode '{episode}' does not exist")
    else:
        episode = default_source_episode(root / "source-episode", progress)
    media_dir = Path(settings.media_dir) if settings.media_dir else root / "playback"
    progress(f"emulated rig: playback files of {episode} in {media_dir}")
    media = prepare_playback(episode, media_dir, settings.max_playback_s)
    progress("emulated rig: starting franky-sim, the XL430 and the NatNet server")
    t0 = time.monotonic()
    hardware = EmulatedHardware(cfg, media, root / "logs").start()
    progress(f"emulated rig: emulators ready in {time.monotonic() - t0:.0f} s (logs in {root / 'logs'})")
    return hardware
