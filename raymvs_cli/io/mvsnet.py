"""MVSNet camera files (``{id:08d}_cam.txt``) and view-pair files (``pair.txt``).

Camera file, exactly as MVSNet (Yao et al., ECCV 2018) and its datasets write it::

    extrinsic
    r11 r12 r13 t1          <- 4x4 world -> camera (cam_from_world)
    r21 r22 r23 t2
    r31 r32 r33 t3
    0 0 0 1

    intrinsic
    fx 0 cx                 <- 3x3 K in pixels of the image the file belongs to
    0 fy cy
    0 0 1

    depth_min depth_interval [depth_num [depth_max]]

Pair file: the number of views N, then per view one line with its id and one line
``n src_0 score_0 src_1 score_1 ...`` (best source first).

Parsing is tolerant of whitespace (extra spaces, blank lines, ``\\r\\n``) but strict about
content: every error names the file and the 1-based line number.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from ..core.types import View
from .atomic import atomic_write_text

# Rotation rows of real cam files are printed with ~6 significant digits.
_ORTHONORMAL_TOL = 1e-3


@dataclass(frozen=True)
class MVSNetCam:
    """The content of one MVSNet camera file.

    Attributes:
        cam_from_world: (4, 4) float64 world -> camera transform.
        K: (3, 3) float64 intrinsics in pixels of the image this file belongs to.
        depth_min: smallest depth hypothesis (scene units, > 0).
        depth_interval: spacing of depth hypotheses (> 0) for the dataset's hypothesis count.
        depth_num: number of hypotheses, when the file gives it (Tanks&Temples, BlendedMVS).
        depth_max: largest depth, when the file gives it.
    """

    cam_from_world: np.ndarray
    K: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None

    def __post_init__(self) -> None:
        T = np.array(self.cam_from_world, dtype=np.float64)
        K = np.array(self.K, dtype=np.float64)
        if T.shape != (4, 4) or K.shape != (3, 3):
            raise ValueError(f"MVSNetCam: need 4x4 extrinsic and 3x3 K, got {T.shape}, {K.shape}")
        T.setflags(write=False)
        K.setflags(write=False)
        object.__setattr__(self, "cam_from_world", T)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "depth_min", float(self.depth_min))
        object.__setattr__(self, "depth_interval", float(self.depth_interval))
        if self.depth_num is not None:
            object.__setattr__(self, "depth_num", int(self.depth_num))
        if self.depth_max is not None:
            object.__setattr__(self, "depth_max", float(self.depth_max))

    def depth_range(
        self, default_num: int = 192, interval_scale: float = 1.0
    ) -> tuple[float, float]:
        """(depth_min, depth_max) of the scene seen by this camera.

        ``depth_max`` from the file when present; otherwise
        ``depth_min + depth_interval * interval_scale * (num - 1)`` with ``num`` the file's
        ``depth_num`` if given, else ``default_num`` (MVSNet's DTU setting: 192 hypotheses,
        interval scale 1.06).
        """
        if self.depth_max is not None:
            return self.depth_min, self.depth_max
        num = self.depth_num if self.depth_num is not None else default_num
        dmax = self.depth_min + self.depth_interval * interval_scale * (num - 1)
        return self.depth_min, dmax

    def view(
        self,
        name: str,
        image_path: Path,
        width: int,
        height: int,
        depth_range: tuple[float, float],
    ) -> View:
        """The :class:`View` of this camera for the ``width`` x ``height`` image at
        ``image_path`` (K as written), with the given (depth_min, depth_max)."""
        return View(
            name=name,
            image_path=image_path,
            K=self.K.copy(),
            cam_from_world=self.cam_from_world.copy(),
            width=width,
            height=height,
            depth_min=depth_range[0],
            depth_max=depth_range[1],
        )


# ---- reading helpers -----------------------------------------------------------------------
def _read_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """Non-empty stripped lines of a text file with their 1-based line numbers."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc
    return [(i + 1, line.strip()) for i, line in enumerate(text.splitlines()) if line.strip()]


def _numbers(path: Path, lineno: int, line: str, count: int | tuple[int, int], what: str):
    """Parse a line of floats; ``count`` is exact or an inclusive (min, max) range."""
    tokens = line.split()
    lo, hi = (count, count) if isinstance(count, int) else count
    if not lo <= len(tokens) <= hi:
        expected = str(lo) if lo == hi else f"{lo} to {hi}"
        raise RaymvsError(
            f"{path}, line {lineno}: {what} needs {expected} numbers, found {len(tokens)}: {line!r}"
        )
    values = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise RaymvsError(f"{path}, line {lineno}: {what}: {tok!r} is not a number") from None
        if not math.isfinite(v):
            raise RaymvsError(f"{path}, line {lineno}: {what}: {tok!r} is not finite")
        values.append(v)
    return values


def read_cam(path: str | os.PathLike) -> MVSNetCam:
    """Read and validate an MVSNet camera file.

    Raises:
        RaymvsError naming the file and line for: missing sections, wrong number of rows or
        numbers, non-numeric values, a rotation that is not orthonormal (or a reflection), a bad
        last extrinsic row, a K that is not ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with
        positive focal lengths, non-positive depth_min / depth_interval / depth_num, or
        depth_max <= depth_min.
    """
    path = Path(path)
    lines = _read_lines(path, "camera file")
    it = iter(lines)

    def next_line(what: str) -> tuple[int, str]:
        try:
            return next(it)
        except StopIteration:
            raise RaymvsError(f"{path}: camera file ends before the {what}") from None

    lineno, line = next_line("'extrinsic' line")
    if line.lower() != "extrinsic":
        raise RaymvsError(f"{path}, line {lineno}: expected 'extrinsic', found {line!r}")
    rows = []
    for r in range(4):
        n, text = next_line(f"extrinsic row {r + 1}")
        if text.lower() == "intrinsic":
            raise RaymvsError(f"{path}, line {n}: extrinsic has {r} rows, expected 4")
        rows.append(_numbers(path, n, text, 4, f"extrinsic row {r + 1}"))
    T = np.array(rows, dtype=np.float64)
    last_row_line = n

    lineno, line = next_line("'intrinsic' line")
    if line.lower() != "intrinsic":
        raise RaymvsError(
            f"{path}, line {lineno}: expected 'intrinsic' after 4 extrinsic rows, found {line!r}"
        )
    rows = []
    for r in range(3):
        n, text = next_line(f"intrinsic row {r + 1}")
        rows.append(_numbers(path, n, text, 3, f"intrinsic row {r + 1}"))
    K = np.array(rows, dtype=np.float64)
    k_line = n - 2

    lineno, line = next_line("depth line 'depth_min depth_interval [depth_num [depth_max]]'")
    depth = _numbers(path, lineno, line, (2, 4), "depth line")
    extra = next(it, None)
    if extra is not None:
        raise RaymvsError(f"{path}, line {extra[0]}: unexpected content after the depth line")

    # ---- validation ----
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise RaymvsError(
            f"{path}, line {last_row_line}: last extrinsic row must be '0 0 0 1', "
            f"got {T[3].tolist()}"
        )
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > _ORTHONORMAL_TOL:
        raise RaymvsError(
            f"{path}, lines {last_row_line - 3}-{last_row_line - 1}: extrinsic rotation is not "
            f"orthonormal (max |R R^T - I| = {err:.3g})"
        )
    if np.linalg.det(R) < 0:
        raise RaymvsError(
            f"{path}, lines {last_row_line - 3}-{last_row_line - 1}: extrinsic rotation is a "
            "reflection (determinant -1)"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise RaymvsError(
            f"{path}, line {k_line}: focal lengths must be positive, K = {K.tolist()}"
        )
    if not (np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9) and abs(K[1, 0]) < 1e-9):
        raise RaymvsError(
            f"{path}, lines {k_line}-{k_line + 2}: intrinsic must be "
            f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    depth_min, depth_interval = depth[0], depth[1]
    if depth_min <= 0:
        raise RaymvsError(f"{path}, line {lineno}: depth_min must be positive, got {depth_min}")
    if depth_interval <= 0:
        raise RaymvsError(
            f"{path}, line {lineno}: depth_interval must be positive, got {depth_interval}"
        )
    depth_num = None
    if len(depth) >= 3:
        if depth[2] != int(depth[2]) or depth[2] < 2:
            raise RaymvsError(
                f"{path}, line {lineno}: depth_num must be an integer >= 2, got {depth[2]}"
            )
        depth_num = int(depth[2])
    depth_max = None
    if len(depth) == 4:
        depth_max = depth[3]
        if depth_max <= depth_min:
            raise RaymvsError(
                f"{path}, line {lineno}: depth_max ({depth_max}) must exceed "
                f"depth_min ({depth_min})"
            )
    return MVSNetCam(T, K, depth_min, depth_interval, depth_num, depth_max)


def _fmt(v: float) -> str:
    """Shortest text that reads back to the same float64."""
    v = float(v)
    return "0.0" if v == 0 else repr(v)


def format_cam(cam: MVSNetCam) -> str:
    """The text of ``cam`` in MVSNet's camera-file layout."""
    lines = ["extrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in cam.cam_from_world]
    lines += ["", "intrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in cam.K]
    depth = [_fmt(cam.depth_min), _fmt(cam.depth_interval)]
    if cam.depth_num is not None or cam.depth_max is not None:
        if cam.depth_num is None:
            raise ValueError("MVSNetCam: depth_max without depth_num cannot be written")
        depth.append(str(int(cam.depth_num)))
        if cam.depth_max is not None:
            depth.append(_fmt(cam.depth_max))
    lines += ["", " ".join(depth), ""]
    return "\n".join(lines)


def write_cam(path: str | os.PathLike, cam: MVSNetCam) -> None:
    """Write ``cam`` as an MVSNet camera file, atomically (all numbers of the depth line)."""
    atomic_write_text(path, format_cam(cam))


# ---- pair files ----------------------------------------------------------------------------
def read_pair(path: str | os.PathLike) -> dict[int, list[tuple[int, float]]]:
    """Read an MVSNet ``pair.txt``.

    Returns:
        ``{ref id: [(src id, score), ...]}`` in file order (best source first).
    Raises:
        RaymvsError naming the file and line: non-integer counts or ids, non-numeric scores, a
        source count that does not match the line, fewer views than announced, duplicate ids.
    """
    path = Path(path)
    lines = _read_lines(path, "pair file")
    if not lines:
        raise RaymvsError(f"{path}: pair file is empty")

    def to_int(lineno: int, tok: str, what: str) -> int:
        try:
            value = int(tok)
        except ValueError:
            try:
                f = float(tok)
            except ValueError:
                f = math.nan
            if not f.is_integer():
                raise RaymvsError(
                    f"{path}, line {lineno}: {what} {tok!r} is not an integer"
                ) from None
            value = int(f)
        if value < 0:
            raise RaymvsError(f"{path}, line {lineno}: {what} {tok!r} is negative")
        return value

    lineno, line = lines[0]
    if len(line.split()) != 1:
        raise RaymvsError(f"{path}, line {lineno}: first line must be the number of views")
    num_views = to_int(lineno, line, "number of views")
    if len(lines) - 1 < 2 * num_views:
        raise RaymvsError(
            f"{path}: announces {num_views} views but has entries for only {(len(lines) - 1) // 2}"
        )
    if len(lines) - 1 > 2 * num_views:
        raise RaymvsError(
            f"{path}, line {lines[1 + 2 * num_views][0]}: more entries than the {num_views} "
            "views announced on line 1"
        )
    pairs: dict[int, list[tuple[int, float]]] = {}
    for k in range(num_views):
        id_line, id_text = lines[1 + 2 * k]
        if len(id_text.split()) != 1:
            raise RaymvsError(
                f"{path}, line {id_line}: expected a view id alone on the line, found {id_text!r}"
            )
        ref = to_int(id_line, id_text, "view id")
        if ref in pairs:
            raise RaymvsError(f"{path}, line {id_line}: view id {ref} appears twice")
        src_line, src_text = lines[2 + 2 * k]
        tokens = src_text.split()
        n = to_int(src_line, tokens[0], "source count")
        if len(tokens) != 1 + 2 * n:
            raise RaymvsError(
                f"{path}, line {src_line}: source count {n} needs {1 + 2 * n} numbers, "
                f"found {len(tokens)}"
            )
        sources = []
        for j in range(n):
            src = to_int(src_line, tokens[1 + 2 * j], "source id")
            try:
                score = float(tokens[2 + 2 * j])
            except ValueError:
                raise RaymvsError(
                    f"{path}, line {src_line}: score {tokens[2 + 2 * j]!r} is not a number"
                ) from None
            if not math.isfinite(score):
                raise RaymvsError(
                    f"{path}, line {src_line}: score {tokens[2 + 2 * j]!r} is not finite"
                )
            sources.append((src, score))
        pairs[ref] = sources
    return pairs


def format_pair(pairs: dict[int, list[tuple[int, float]]]) -> str:
    """The text of a ``pair.txt`` for ``pairs`` (views in ascending id order)."""
    lines = [str(len(pairs))]
    for ref in sorted(pairs):
        sources = pairs[ref]
        lines.append(str(int(ref)))
        items = [str(len(sources))]
        for src, score in sources:
            items += [str(int(src)), _fmt(score)]
        lines.append(" ".join(items))
    return "\n".join(lines) + "\n"


def write_pair(path: str | os.PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write ``pairs`` as an MVSNet ``pair.txt``, atomically."""
    atomic_write_text(path, format_pair(pairs))
