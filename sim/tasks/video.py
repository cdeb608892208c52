"""Videos of simulated episodes: the wrist camera and an outside camera side by side, with a caption."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import ConfigurationError
from sim.tasks.env import TaskEnv

ImageU8 = npt.NDArray[np.uint8]


class EpisodeVideo:
    """Collects frames (call :meth:`add` after every env step) and writes MP4 (imageio-ffmpeg) or GIF."""

    def __init__(self, path: str | Path, size: tuple[int, int] = (320, 240), every: int = 1) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in (".mp4", ".gif"):
            raise ConfigurationError(f"--render {self.path}: the video must end in .mp4 or .gif")
        self.size = size
        self.every = max(1, int(every))
        self.frames: list[ImageU8] = []
        self._count = 0

    def add(self, env: TaskEnv, obs: dict[str, Any], caption: str = "", force: bool = False) -> None:
        """Render the current state (wrist | scene) with ``caption`` and the pad force."""
        self._count += 1
        if not force and (self._count - 1) % self.every:
            return
        w, h = self.size
        wrist = env.render_wrist(w, h)
        scene = env.render_scene(w, h)
        frame = np.concatenate([wrist, scene], axis=1)
        fz = float(obs["force_z_n"])
        lines = [
            f"{env.task.name}  t={env.world.time_s:5.2f} s  Fz={fz:+.2f} N  width={obs['width_m'] * 1000:4.1f} mm",
            caption,
        ]
        texts = [t for t in lines if t]
        band = np.zeros((16 * len(texts) + 6, frame.shape[1], 3), dtype=np.uint8)
        for i, text in enumerate(texts):
            cv2.putText(band, text, (6, 14 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        frame = np.ascontiguousarray(np.concatenate([band, frame], axis=0))
        self.frames.append(frame)

    def write(self, fps: float = 25.0) -> Path:
        """Write the collected frames; returns the path."""
        import imageio.v2 as imageio

        if not self.frames:
            raise ConfigurationError("no frames to write: run at least one step")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix.lower() == ".mp4":
            writer: Any = imageio.get_writer(self.path, fps=fps / self.every, codec="libx264", macro_block_size=8)
            with writer:
                for f in self.frames:
                    writer.append_data(f)
        else:
            imageio.mimsave(self.path, [f[::2, ::2] for f in self.frames], duration=self.every / fps, loop=0)
        return self.path
