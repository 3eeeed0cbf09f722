"""Frames from a walk's video (PyAV): the sharpest frame of each window.

A window is ``1 / fps`` seconds of video (by the frames' timestamps), or ``every`` frames.
Within a window the frame with the largest sharpness score is kept (a walking camera blurs
some frames; the sharpest of a few neighbours matches best). Frames are named by their index
in the video (``000123.jpg``, 0-based) and turned upright by the video's display rotation.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from msapr.config.extras import install_hint
from msapr.mapping.capture import CaptureError
from msapr.storage.atomic import write_bytes

_SCORE_WIDTH = 320  # sharpness is scored on a copy this wide: cheap and ranks the same


def sharpness(gray: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of a (H, W) grey image: larger is sharper."""
    g = np.asarray(gray, np.float32)
    lap = (g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1]) - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def _open(path: Path):
    try:
        import av
    except ImportError as e:  # pragma: no cover - av comes with the map extra
        raise CaptureError(f"{path}: reading videos needs PyAV, which the map extra "
                           f"brings: {install_hint('map')}") from e
    try:
        container = av.open(str(path))
        stream = container.streams.video[0]
    except (av.error.FFmpegError, IndexError, OSError) as e:
        raise CaptureError(f"{path}: not a video that can be decoded ({e}); convert it "
                           "(e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or use a folder of "
                           "frames") from None
    stream.thread_type = "AUTO"
    return container, stream


def _window_of(frame, index: int, start: float | None, fps: float, every: int) -> int:
    if every > 0:
        return index // every
    t = frame.time
    if t is None:
        return index  # no timestamps: every frame its own window
    return int(np.floor((t - (start or 0.0)) * fps + 1e-9))


def _encode(frame, rotation: int) -> bytes:
    import io

    img = frame.to_image()
    turns = (-rotation // 90) % 4  # display rotation is counter-clockwise in degrees
    if turns:
        img = img.rotate(90 * turns, expand=True)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=95, subsampling=0)
    return buf.getvalue()


def _resized(frame, max_size: int):
    w, h = frame.width, frame.height
    if max_size <= 0 or max(w, h) <= max_size:
        return frame
    k = max_size / max(w, h)
    return frame.reformat(width=max(2, round(w * k)), height=max(2, round(h * k)))


def sample_video(path: Path, folder: Path, sampling, log) -> Iterator[tuple[int, str]]:
    """Write the kept frames of ``path`` into ``folder``; yields ``(index, file name)``."""
    import av

    container, stream = _open(path)
    best = None  # (score, index, frame) of the current window
    window = None
    start = None
    count = 0
    try:
        for index, frame in enumerate(container.decode(stream)):
            count += 1
            if start is None:
                start = frame.time
            w = _window_of(frame, index, start, sampling.fps, sampling.every)
            if window is not None and w != window and best is not None:
                yield _write(best, folder, sampling.max_size)
                best = None
            window = w
            small = frame.reformat(width=_SCORE_WIDTH,
                                   height=max(2, round(frame.height * _SCORE_WIDTH / frame.width)),
                                   format="gray")
            score = sharpness(small.to_ndarray())
            if best is None or score > best[0]:
                best = (score, index, frame)
        if best is not None:
            yield _write(best, folder, sampling.max_size)
    except av.error.FFmpegError as e:
        raise CaptureError(f"{path}: the video breaks off at frame {count} ({e}); convert it "
                           "again or cut it before that frame") from None
    finally:
        container.close()
    if count == 0:
        raise CaptureError(f"{path}: the video has no frames that decode")
    log(f"{path.name}: {count} video frames")


def _write(best, folder: Path, max_size: int) -> tuple[int, str]:
    _, index, frame = best
    rotation = int(getattr(frame, "rotation", 0) or 0)
    name = f"{index:06d}.jpg"
    write_bytes(folder / name, _encode(_resized(frame, max_size), rotation))
    return index, name
