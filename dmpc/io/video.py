"""Write RGB frames to a video file: MP4 through imageio-ffmpeg, GIF through Pillow.

The container is chosen by the file extension: ``.mp4`` / ``.m4v`` / ``.mov`` / ``.mkv`` (H.264,
yuv420p, playable in browsers) or ``.gif`` (looping, frame time rounded to 10 ms). When no ffmpeg
binary is available (``imageio-ffmpeg`` ships one; it can be missing on unusual platforms), an MP4
request falls back to a GIF beside it (``run.mp4`` -> ``run.gif``) with a warning, and the writer's
``path`` says where the frames went.

Frames are (H, W, 3) uint8 arrays (float arrays in [0, 1] are accepted and converted); every frame
of a video must have the same size. Odd sizes are padded by one edge pixel for H.264.

    with VideoWriter("out.mp4", fps=50) as video:
        for frame in frames:
            video.append(frame)
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from dmpc.errors import DmpcError

MP4_EXTENSIONS = (".mp4", ".m4v", ".mov", ".mkv")
GIF_EXTENSIONS = (".gif",)


def ffmpeg_available() -> bool:
    """Whether imageio-ffmpeg can find an ffmpeg executable."""
    try:
        import imageio_ffmpeg

        return bool(imageio_ffmpeg.get_ffmpeg_exe())
    except Exception:
        return False


def _as_uint8(frame: Any) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise DmpcError(f"video frame: expected (H, W, 3) RGB, got shape {arr.shape}")
    if arr.shape[2] == 4:
        arr = arr[..., :3]
    if arr.dtype != np.uint8:
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.clip(arr * 255.0 + 0.5, 0, 255).astype(np.uint8)
        else:
            arr = np.clip(arr, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr)


class VideoWriter:
    """Streams frames to ``path`` (MP4 or GIF by extension); use as a context manager."""

    def __init__(self, path: str | os.PathLike[str], fps: float = 50.0, *, quality: float = 7.0) -> None:
        self.requested = Path(path)
        ext = self.requested.suffix.lower()
        if ext not in MP4_EXTENSIONS + GIF_EXTENSIONS:
            valid = ", ".join(MP4_EXTENSIONS + GIF_EXTENSIONS)
            raise DmpcError(f"{self.requested}: unknown video extension '{ext or '(none)'}'; valid: {valid}")
        if not (np.isfinite(fps) and fps > 0):
            raise DmpcError(f"video fps: must be a positive number, got {fps}")
        self.fps = float(fps)
        self.quality = float(quality)
        self.kind = "mp4" if ext in MP4_EXTENSIONS else "gif"
        if self.kind == "mp4" and not ffmpeg_available():
            warnings.warn(f"no ffmpeg available: writing {self.requested.with_suffix('.gif')} instead of "
                          f"{self.requested}", RuntimeWarning, stacklevel=2)
            self.kind = "gif"
        self.path = self.requested if self.kind == "mp4" or ext == ".gif" else self.requested.with_suffix(".gif")
        if not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self._size: tuple[int, int] | None = None
        self._ffmpeg: Any = None
        self._gif: list[np.ndarray] = []
        self._closed = False

    def append(self, frame: Any) -> None:
        """Add one (H, W, 3) frame."""
        if self._closed:
            raise DmpcError(f"{self.path}: video writer is closed")
        img = _as_uint8(frame)
        h, w = img.shape[:2]
        if self._size is None:
            self._size = (h, w)
        elif self._size != (h, w):
            raise DmpcError(f"video frame {self.frames}: size {w}x{h} differs from the first frame's "
                            f"{self._size[1]}x{self._size[0]}")
        if self.kind == "mp4":
            self._append_mp4(img)
        else:
            self._gif.append(img)
        self.frames += 1

    def extend(self, frames: Iterable[Any]) -> None:
        for frame in frames:
            self.append(frame)

    def _append_mp4(self, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        if h % 2 or w % 2:  # yuv420p needs even sizes
            img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        if self._ffmpeg is None:
            import imageio_ffmpeg

            self._ffmpeg = imageio_ffmpeg.write_frames(
                str(self.path), (img.shape[1], img.shape[0]), fps=self.fps, codec="libx264", pix_fmt_in="rgb24",
                pix_fmt_out="yuv420p", quality=self.quality, macro_block_size=1, ffmpeg_log_level="error",
            )
            self._ffmpeg.send(None)
        self._ffmpeg.send(img.tobytes())

    def close(self) -> Path:
        """Finish the file; returns the path written."""
        if self._closed:
            return self.path
        self._closed = True
        if self.frames == 0:
            raise DmpcError(f"{self.path}: no frames to write")
        if self.kind == "mp4":
            self._ffmpeg.close()
        else:
            from PIL import Image

            images = [Image.fromarray(f) for f in self._gif]
            duration = max(10, int(round(1000.0 / self.fps / 10.0)) * 10)
            images[0].save(self.path, save_all=True, append_images=images[1:], duration=duration, loop=0,
                           optimize=False)
            self._gif = []
        return self.path

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:  # an error mid-video: close what is open, keep the error
            self._closed = True
            if self._ffmpeg is not None:
                with contextlib.suppress(Exception):
                    self._ffmpeg.close()


def write_video(path: str | os.PathLike[str], frames: Iterable[Any], fps: float = 50.0) -> Path:
    """Write ``frames`` to ``path`` (MP4 or GIF by extension); returns the path written."""
    with VideoWriter(path, fps) as video:
        video.extend(frames)
    return video.path


__all__ = ["VideoWriter", "ffmpeg_available", "write_video"]
