"""Video input: a clip -> the sharpest frame of each time slot, as photos for the pipeline.

Steps of :func:`extract_frames` (one decoding pass, OpenCV's ``cv2.VideoCapture``):

1. Each decoded frame gets its time stamp (the container's; where that does not advance, the
   previous one + 1 / the clip's frame rate) and its sharpness (:func:`sharpness`: the variance
   of the Laplacian of the grey image; motion blur and defocus lower it).
2. Time is cut into slots of ``1 / fps`` seconds from the first frame; the sharpest frame of
   each slot wins (the first of equals). While decoding, only the current slot's best frame is
   held in memory; each slot's winner is written to ``out_dir/.staging``.
3. With more slots than ``max_frames``, ``max_frames`` of them are kept, evenly spread over the
   clip (:func:`spread`).
4. The kept frames become ``out_dir/frame_000000.jpg``, ... (JPEG quality 95) in time order,
   and ``out_dir/frames.json`` records the clip (path, size, modification time) and the
   options: a rerun with the same clip and options reuses the frames (resumable); anything else
   extracts them again.

:func:`select_frames` is steps 1-3 on given time stamps and scores (pure), the reference the
streaming extraction follows.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from .atomic import atomic_write_text
from .images import IMAGE_EXTENSIONS, write_image

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
"""Suffixes taken for a clip; any other file that is not a photo is tried as one too."""
JPEG_QUALITY = 95
MIN_FRAMES = 3
FALLBACK_FPS = 30.0
"""Frame rate assumed when a clip declares none (only for time stamps that do not advance)."""
_RECORD = "frames.json"


def is_video(path: str | os.PathLike) -> bool:
    """Whether ``path`` is taken as a clip: a file (not a folder) that is not a photo by its
    suffix (:data:`VIDEO_EXTENSIONS` or any other non-image suffix: OpenCV decides)."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() not in IMAGE_EXTENSIONS


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: higher is sharper.

    Args:
        frame: (H, W, 3) uint8 BGR (as OpenCV decodes) or (H, W) grey.
    """
    grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def time_slots(times: Sequence[float], fps: float) -> np.ndarray:
    """(N,) int64 slot of each time stamp (seconds): slots of ``1 / fps`` s from the first."""
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    t = np.asarray(times, dtype=np.float64)
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.floor((t - t[0]) * fps + 1e-6).astype(np.int64)


def spread(n: int, k: int) -> list[int]:
    """``min(n, k)`` indices of ``range(n)`` evenly spread, first and last included, sorted."""
    if n <= k:
        return list(range(n))
    if k == 1:
        return [0]
    # steps of (n - 1) / (k - 1) >= 1 round to distinct integers
    return [int(i) for i in np.round(np.linspace(0, n - 1, k))]


def select_frames(
    times: Sequence[float], scores: Sequence[float], fps: float, max_frames: int
) -> list[int]:
    """The frames to keep (module steps 2-3), as indices into ``times`` in time order.

    Args:
        times: (N,) time stamp of each frame in seconds, non-decreasing.
        scores: (N,) sharpness of each frame.
        fps: kept frames per second of clip (one per slot of ``1 / fps`` s).
        max_frames: at most this many (slots evenly spread when there are more).
    """
    if len(times) != len(scores):
        raise ValueError(f"select_frames: {len(times)} times but {len(scores)} scores")
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    slots = time_slots(times, fps)
    winners: list[int] = []
    for i, slot in enumerate(slots):
        if winners and slots[winners[-1]] == slot:
            if scores[i] > scores[winners[-1]]:
                winners[-1] = i
        else:
            winners.append(i)
    return [winners[k] for k in spread(len(winners), max_frames)]


def _clip_record(video: Path, fps: float, max_frames: int) -> dict:
    st = video.stat()
    return {
        "video": str(video.resolve()),
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "fps": float(fps),
        "max_frames": int(max_frames),
        "jpeg_quality": JPEG_QUALITY,
    }


def check_video(video: str | os.PathLike) -> None:
    """Raise RaymvsError now (before any long work) unless ``video`` decodes a first frame."""
    video = Path(video)
    if not video.is_file():
        raise RaymvsError(f"{video}: video not found")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # our one-line error, not FFmpeg's
    capture = cv2.VideoCapture(str(video))
    try:
        ok = capture.isOpened() and capture.read()[0]
    finally:
        capture.release()
    if not ok:
        raise RaymvsError(f"{video}: not a readable video (corrupt or unsupported format)")


def cached_frames(out_dir: str | os.PathLike, record: dict) -> list[Path] | None:
    """The frames of an earlier extraction into ``out_dir`` made from ``record``'s clip and
    options, or None (none, other clip or options, or a frame missing)."""
    out_dir = Path(out_dir)
    try:
        data = json.loads((out_dir / _RECORD).read_text())
        if data["clip"] != record:
            return None
        paths = [out_dir / name for name in data["frames"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return paths if paths and all(p.is_file() for p in paths) else None


def frames_identity(out_dir: str | os.PathLike) -> dict | None:
    """What identifies the frames in ``out_dir`` (their clip, options, time stamps), for the
    SfM cache, or None when there is no finished extraction."""
    try:
        data = json.loads((Path(out_dir) / _RECORD).read_text())
        return {"clip": data["clip"], "times": data["times"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def extract_frames(
    video: str | os.PathLike,
    out_dir: str | os.PathLike,
    fps: float = 2.0,
    max_frames: int = 200,
    progress: ProgressFn = no_progress,
) -> list[Path]:
    """Decode ``video`` and write the sharpest frame of each time slot (module docstring).

    Args:
        video: the clip (any format OpenCV's FFmpeg backend reads).
        out_dir: the frames' folder (``WORK/frames``); earlier frames there are replaced.
        fps: frames kept per second of clip.
        max_frames: at most this many frames (at least 3).
        progress: progress callback (frames decoded).
    Returns:
        the frame files in time order.
    Raises:
        RaymvsError: no such file, not a decodable video, or fewer than 3 frames to keep.
    """
    video, out_dir = Path(video), Path(out_dir)
    if fps <= 0:
        raise RaymvsError(f"--fps must be positive, got {fps:g}")
    if max_frames < MIN_FRAMES:
        raise RaymvsError(f"--max-frames must be at least {MIN_FRAMES}, got {max_frames}")
    if not video.is_file():
        raise RaymvsError(f"{video}: video not found")
    record = _clip_record(video, fps, max_frames)
    cached = cached_frames(out_dir, record)
    if cached is not None:
        log.info("reusing %d frames of %s from %s", len(cached), video.name, out_dir)
        return cached

    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # our one-line error, not FFmpeg's
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise RaymvsError(f"{video}: not a readable video (corrupt or unsupported format)")
    try:
        frames, times, scores = _decode(capture, video, out_dir, fps, progress)
    finally:
        capture.release()
    keep = spread(len(frames), max_frames)
    if len(keep) < MIN_FRAMES:
        raise RaymvsError(
            f"{video}: {len(keep)} frame(s) at {fps:g} per second; multi-view stereo needs at "
            f"least {MIN_FRAMES} (a longer clip or a higher --fps)"
        )
    for old in out_dir.glob("frame_*.jpg"):
        old.unlink()
    paths = []
    for k, j in enumerate(keep):
        path = out_dir / f"frame_{k:06d}.jpg"
        os.replace(frames[j], path)
        paths.append(path)
    shutil.rmtree(out_dir / ".staging", ignore_errors=True)
    data = {
        "clip": record,
        "frames": [p.name for p in paths],
        "times": [round(times[j], 6) for j in keep],
        "sharpness": [round(scores[j], 3) for j in keep],
        "slots": len(frames),
    }
    atomic_write_text(out_dir / _RECORD, json.dumps(data, indent=1) + "\n")
    log.info(
        "%s: kept %d frames (%d slots of %.3g s)", video.name, len(paths), len(frames), 1 / fps
    )
    return paths


def _decode(
    capture, video: Path, out_dir: Path, fps: float, progress: ProgressFn
) -> tuple[list[Path], list[float], list[float]]:
    """Module steps 1-2: each slot's sharpest frame written to ``out_dir/.staging``.

    Returns:
        (staged files, their time stamps, their sharpness), one per slot in time order.
    """
    (out_dir / _RECORD).unlink(missing_ok=True)
    staging = out_dir / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    rate = capture.get(cv2.CAP_PROP_FPS)
    step = 1.0 / rate if rate and math.isfinite(rate) and rate > 0 else 1.0 / FALLBACK_FPS
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    total_or_none = total if total > 0 else None
    task = f"video: choosing frames of {video.name}"
    progress(task, 0, total_or_none)
    staged: list[Path] = []
    times: list[float] = []
    scores: list[float] = []
    best = None  # (frame, time, score) of the current slot
    t0 = t_prev = None
    current = -1
    n = 0

    def flush() -> None:
        frame, t, score = best
        path = staging / f"slot_{len(staged):06d}.jpg"
        write_image(path, np.ascontiguousarray(frame[:, :, ::-1]), JPEG_QUALITY)
        staged.append(path)
        times.append(t)
        scores.append(score)

    while True:
        ok, frame = capture.read()
        if not ok or frame is None:
            break
        t = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if t_prev is None and not math.isfinite(t):
            t = 0.0
        elif t_prev is not None and not (math.isfinite(t) and t > t_prev):
            t = t_prev + step  # no usable time stamp: count frames
        if t0 is None:
            t0 = t
        t_prev = t
        slot = int(time_slots([t0, t], fps)[1])
        score = sharpness(frame)
        if slot != current:
            if best is not None:
                flush()
            best, current = (frame, t, score), slot
        elif score > best[2]:
            best = (frame, t, score)
        n += 1
        if n % 10 == 0:
            progress(task, n, total_or_none)
    if best is None:
        raise RaymvsError(f"{video}: not a readable video (no frame could be decoded)")
    flush()
    progress(task, n, n)
    return staged, [t - t0 for t in times], scores
