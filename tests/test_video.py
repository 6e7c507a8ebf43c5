"""Video input: the sharpest frame of each time slot, at most --max-frames, in time order;
reused when the clip and options are unchanged; a corrupt clip is a one-line error."""

import json
import os

import cv2
import numpy as np
import pytest
from test_pipeline_errors import assert_one_line_error, run_cli

from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.io import video
from raymvs_cli.io.video import extract_frames, select_frames, sharpness, spread

RATE = 10.0  # frames per second of the test clips
SIZE = (96, 64)  # (W, H)


def _texture(seed=0):
    """Blobs of ~4 px (sharp enough to tell blur, coarse enough to survive mp4v)."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 255, (SIZE[1] // 4, SIZE[0] // 4, 3), dtype=np.uint8)
    return cv2.resize(noise, SIZE, interpolation=cv2.INTER_CUBIC)


def _frames(n, sharp):
    """n BGR frames of a texture sliding 1 px per frame; all but the ``sharp`` ones blurred."""
    tex = np.tile(_texture(), (1, 2, 1))
    frames = []
    for i in range(n):
        frame = np.ascontiguousarray(tex[:, i : i + SIZE[0]])
        if i not in sharp:
            frame = cv2.GaussianBlur(frame, (0, 0), 2.5)
        frames.append(frame)
    return frames


def _write_clip(path, frames):
    """The frames as a clip: mp4v in .mp4 (this OpenCV build writes it), else MJPG in .avi."""
    fourcc = "mp4v" if path.suffix == ".mp4" else "MJPG"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), RATE, SIZE)
    assert writer.isOpened(), f"this OpenCV cannot write {fourcc} into {path.suffix}"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def test_sharpness_prefers_sharp_frames():
    sharp = _texture()
    blurred = cv2.GaussianBlur(sharp, (0, 0), 1.5)
    assert sharpness(sharp) > 3 * sharpness(blurred) > 0
    assert sharpness(np.full((20, 30), 128, np.uint8)) == 0.0
    grey = cv2.cvtColor(sharp, cv2.COLOR_BGR2GRAY)
    assert sharpness(sharp) == pytest.approx(sharpness(grey))


def test_select_frames_by_hand():
    # 10 frames per second, slots of 0.5 s: frames 0-4, 5-9, 10-14, 15-16
    times = [i / 10 for i in range(17)]
    scores = [1, 5, 2, 5, 0, 9, 1, 1, 1, 1, 0, 0, 0, 0, 3, 2, 4]
    assert select_frames(times, scores, 2.0, 100) == [1, 5, 14, 16]  # first of equals: 1
    assert select_frames(times, scores, 2.0, 2) == [1, 16]  # first and last slot
    assert select_frames(times, scores, 2.0, 3) == [1, 14, 16]  # slots 0, round(1.5) = 2, 3
    # one slot per frame when fps exceeds the clip's rate
    assert select_frames(times[:4], scores[:4], 20.0, 10) == [0, 1, 2, 3]
    assert spread(6, 4) == [0, 2, 3, 5] and spread(3, 5) == [0, 1, 2]
    assert spread(20, 5) == [0, 5, 10, 14, 19]


@pytest.mark.parametrize("suffix", [".mp4", ".avi"])
def test_extract_frames_keeps_the_sharp_frame_of_each_slot(tmp_path, suffix):
    sharp = [1, 8, 12, 19, 20, 28]  # one per slot of 5 frames (fps 2 at 10 frames/s)
    frames = _frames(30, sharp)
    clip = _write_clip(tmp_path / f"clip{suffix}", frames)
    out = tmp_path / "work" / "frames"
    progress = []
    paths = extract_frames(
        clip, out, fps=2.0, max_frames=200, progress=lambda *a: progress.append(a)
    )
    assert [p.name for p in paths] == [f"frame_{k:06d}.jpg" for k in range(6)]
    record = json.loads((out / "frames.json").read_text())
    np.testing.assert_allclose(record["times"], [i / RATE for i in sharp], atol=1e-6)
    for path, i in zip(paths, sharp, strict=True):
        written = cv2.imread(str(path)).astype(np.float64)
        diffs = [np.abs(written - f).mean() for f in frames]
        assert int(np.argmin(diffs)) == i  # the very frame, not a neighbour or a blurred one
    assert progress[-1][1] == progress[-1][2] == 30
    assert not (out / ".staging").exists()

    # at most --max-frames: slots evenly spread, still in time order
    paths = extract_frames(clip, out, fps=2.0, max_frames=4)
    assert len(paths) == 4 and not (out / "frame_000004.jpg").exists()
    record = json.loads((out / "frames.json").read_text())
    np.testing.assert_allclose(record["times"], [0.1, 1.2, 1.9, 2.8], atol=1e-6)


def test_extracted_frames_are_reused_until_the_clip_or_options_change(tmp_path, monkeypatch):
    clip = _write_clip(tmp_path / "clip.mp4", _frames(20, {2, 7, 12, 17}))
    out = tmp_path / "frames"
    first = extract_frames(clip, out, fps=2.0, max_frames=10)
    stamp = [p.stat().st_mtime_ns for p in first]

    def no_decoding(*args, **kwargs):
        raise AssertionError("the frames must be reused")

    monkeypatch.setattr(video.cv2, "VideoCapture", no_decoding)
    again = extract_frames(clip, out, fps=2.0, max_frames=10)
    assert again == first and [p.stat().st_mtime_ns for p in again] == stamp
    monkeypatch.undo()
    assert len(extract_frames(clip, out, fps=4.0, max_frames=10)) == 8  # other options
    os.utime(clip, ns=(clip.stat().st_atime_ns, clip.stat().st_mtime_ns + 10**9))
    assert len(extract_frames(clip, out, fps=2.0, max_frames=10)) == 4  # the clip changed


def test_bad_clips(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(RaymvsError, match="bad.mp4: not a readable video"):
        extract_frames(bad, tmp_path / "frames")
    short = _write_clip(tmp_path / "short.mp4", _frames(4, set()))  # 0.4 s: one slot at 2 fps
    with pytest.raises(RaymvsError, match=r"1 frame\(s\) at 2 per second; .* at least 3"):
        extract_frames(short, tmp_path / "frames")
    with pytest.raises(RaymvsError, match="video not found"):
        extract_frames(tmp_path / "nope.mp4", tmp_path / "frames")


def test_reconstruct_from_a_corrupt_clip_is_one_error_line(tmp_path, capsys):
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(np.random.default_rng(1).integers(0, 256, 10_000, dtype=np.uint8).tobytes())
    out = tmp_path / "o.ply"
    code, _, err = run_cli(["reconstruct", str(bad), str(out)], capsys)
    assert_one_line_error(code, err, "clip.mp4: not a readable video")
    assert not out.exists() and not (tmp_path / "o_work").exists()
    # a photo is not a clip, --fps needs one, masks cannot go with one
    photo = tmp_path / "one.jpg"
    cv2.imwrite(str(photo), _texture())
    code, _, err = run_cli(["reconstruct", str(photo), str(out)], capsys)
    assert_one_line_error(code, err, "a single photo")
    code, _, err = run_cli(["reconstruct", str(tmp_path), str(out), "--fps", "3"], capsys)
    assert code == 2 and "--fps" in err
    clip = _write_clip(tmp_path / "ok.mp4", _frames(30, set()))
    argv = ["reconstruct", str(clip), str(out), "--masks", str(tmp_path)]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, "masks cannot be used with a video")
    assert not (tmp_path / "o_work").exists()
