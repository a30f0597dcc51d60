"""Frames out of a video: the sharpest frame of each of N even windows.

Sharpness is the variance of the Laplacian of the frame's luma (a blurred frame, from motion or
focus, has little high-frequency energy), measured at the size the frame is kept at. The video
is decoded twice through imageio's FFMPEG plugin (imageio-ffmpeg, a core dependency, ships the
ffmpeg binary; PyAV is not needed): once to score every frame, once to write the chosen ones, so
only one frame is in memory at a time however long the video.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ppo_nerf.capture.photos import first_line, fit_size, resize_rgb
from ppo_nerf.data.images import write_png
from ppo_nerf.errors import PPONeRFError

PLUGIN = "FFMPEG"
"""imageio's plugin for video files (imageio-ffmpeg)."""
_LUMA = np.array([0.299, 0.587, 0.114])  # ITU-R BT.601


def laplacian_variance(rgb: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of the luma of an RGB (H, W, 3) or grey (H, W) image
    (values 0..255 for uint8), over the interior pixels: the sharpness score."""
    a = np.asarray(rgb, dtype=np.float64)
    grey = a @ _LUMA if a.ndim == 3 else a
    if grey.shape[0] < 3 or grey.shape[1] < 3:
        return 0.0
    lap = (grey[:-2, 1:-1] + grey[2:, 1:-1] + grey[1:-1, :-2] + grey[1:-1, 2:] - 4.0 * grey[1:-1, 1:-1])
    return float(lap.var())


def windows(n_frames: int, n_windows: int) -> list[tuple[int, int]]:
    """``n_windows`` even, contiguous windows [start, end) over ``n_frames`` frames (fewer where the video
    has fewer frames: one frame each)."""
    k = min(n_windows, n_frames)
    return [(i * n_frames // k, (i + 1) * n_frames // k) for i in range(k)]


def sharpest_per_window(scores: list[float], n_windows: int) -> list[int]:
    """The index of the highest score in each window (the first one on ties), in time order."""
    return [start + int(np.argmax(scores[start:end])) for start, end in windows(len(scores), n_windows)]


def _frames(path: Path) -> Iterator[np.ndarray]:
    import imageio.v3 as iio

    try:
        for frame in iio.imiter(path, plugin=PLUGIN):
            yield np.asarray(frame)[..., :3]
    except PPONeRFError:
        raise
    except Exception as e:  # noqa: BLE001 - ffmpeg's many ways of failing on a bad file
        raise PPONeRFError(f"{path}: cannot read the video ({first_line(e)})") from None


def probe_video(path: Path) -> tuple[int, int]:
    """(width, height) of the video's first frame; PPONeRFError where the file is missing, not a video or
    has no frames."""
    path = Path(path)
    if not path.is_file():
        raise PPONeRFError(f"{path}: video file not found" if not path.exists() else f"{path}: not a file")
    for frame in _frames(path):
        return frame.shape[1], frame.shape[0]
    raise PPONeRFError(f"{path}: the video has no frames")


def extract_frames(path: Path, n_frames: int, max_size: int | None, out_dir: Path,
                   log: Callable[[str], None] | None = None) -> list[str]:
    """Writes the sharpest frame of each of ``n_frames`` even windows of the video as
    ``out_dir/frame_IIIII.png`` (IIIII: the frame's index in the video), fitted to ``max_size``;
    returns the file names in time order."""
    path = Path(path)
    w, h = probe_video(path)
    size = fit_size(w, h, max_size)
    scores = []
    for frame in _frames(path):
        if (frame.shape[1], frame.shape[0]) != (w, h):
            raise PPONeRFError(f"{path}: frame {len(scores)} is {frame.shape[1]}x{frame.shape[0]}, "
                               f"the first is {w}x{h}")
        scores.append(laplacian_variance(resize_rgb(frame, size)))
    chosen = sharpest_per_window(scores, n_frames)
    if log:
        log(f"  {len(scores)} frames of {w}x{h}: keeping the sharpest of each of {len(chosen)} windows at "
            f"{size[0]}x{size[1]}")
    out_dir.mkdir(parents=True, exist_ok=True)
    wanted, names = set(chosen), []
    for i, frame in enumerate(_frames(path)):
        if i in wanted:
            name = f"frame_{i:05d}.png"
            write_png(out_dir / name, resize_rgb(frame, size))
            names.append(name)
    if len(names) != len(chosen):  # the second decode ended early: the file changed, or ffmpeg gave up
        raise PPONeRFError(f"{path}: the video gave {len(scores)} frames once and fewer the second time")
    return names
