"""Multi-stream recorder and raw episode files (MCAP + ``episode.json``), and their reader."""

from farm_core.recording.episode import EpisodeMeta, StreamStats, read_meta, scan_episodes
from farm_core.recording.reader import EpisodeData, StreamData, read_episode
from farm_core.recording.recorder import Recorder
from farm_core.recording.recorder_config import DerivedStream, RecorderConfig

__all__ = [
    "DerivedStream",
    "EpisodeData",
    "EpisodeMeta",
    "Recorder",
    "RecorderConfig",
    "StreamData",
    "StreamStats",
    "read_episode",
    "read_meta",
    "scan_episodes",
]
