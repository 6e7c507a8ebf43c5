"""The run's contact sheet, ``work/report.png``: every photo's depth at a glance, and the cloud.

Layout (pixels; :func:`sheet_layout` computes it):

- a header ``HEADER_H`` high: the title and summary lines on the left; on the right the cloud
  rendered as ``raymvs view --png`` renders it (from the photos' side), ``CLOUD_W x CLOUD_H``;
- then one cell per photo (the views and the photos SfM did not register, in name order), in
  a grid of ``columns`` cells per row, as few columns as keep the sheet within ``MAX_SIDE`` on
  both sides (one row per photo when they fit). A cell is a name line (``NAME_H``: view name and
  its fused points) over 4 tiles of ``tile_w x tile_h`` (``TILE_W`` wide unless the sheet
  would exceed ``MAX_SIDE``; the height from the views' median aspect), each labelled: the photo
  (with ``--masks``, the masked-out part darkened), the depth (turbo, near = blue), the
  confidence (grey levels), and the pixels the consistency filter kept (white).
- A photo SfM did not register gets one red tile "not registered" instead of its maps; a view
  without a depth map (no source views) a red "no depth map" tile; a view that gave no point a
  red frame around its cell.

The depth maps are read from the small PNGs the depth stage writes (``depth/NAME.png``,
``NAME_conf.png``) and from the PFMs only when the PNGs were not written (``save_png=false``);
photos are decoded at 1/2, 1/4 or 1/8 of their size where the format allows (JPEG).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .core.errors import RaymvsError
from .core.types import View
from .io.images import image_size, read_image, write_image
from .io.workdir import PreparedViews

log = logging.getLogger(__name__)

TILE_W = 160
"""Width of a thumbnail tile."""
TILES = 4
"""Tiles per cell: photo, depth, confidence, kept."""
GAP = 4
"""Pixels between the tiles of a cell."""
CELL_GAP = 12
"""Pixels between cells."""
NAME_H = 18
"""Height of a cell's name line."""
PAD = 10
"""Margin around the sheet."""
CLOUD_W, CLOUD_H = 640, 480
"""Size of the cloud's picture."""
TEXT_W = 520
"""Width reserved for the summary text left of the cloud."""
HEADER_H = CLOUD_H + PAD
"""Height of the header (cloud picture + gap), below the top margin."""
MAX_SIDE = 4000
"""The sheet's longest side stays within this (tiles shrink when needed)."""
MAX_POINTS = 80_000
"""Points rendered in the cloud's picture (a random subset of bigger clouds)."""

BACKGROUND = (34, 34, 34)
TEXT = (235, 235, 235)
RED = (200, 30, 30)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class Layout:
    """Sizes of a contact sheet (module docstring)."""

    columns: int
    rows: int
    tile_w: int
    tile_h: int
    width: int
    height: int

    @property
    def cell_w(self) -> int:
        return TILES * self.tile_w + (TILES - 1) * GAP

    @property
    def cell_h(self) -> int:
        return NAME_H + self.tile_h

    def cell_origin(self, k: int) -> tuple[int, int]:
        """(x, y) of the top-left corner of cell ``k`` (row-major)."""
        r, c = divmod(k, self.columns)
        return PAD + c * (self.cell_w + CELL_GAP), PAD + HEADER_H + r * (self.cell_h + CELL_GAP)

    def tile_origin(self, k: int, t: int) -> tuple[int, int]:
        """(x, y) of the top-left corner of tile ``t`` of cell ``k``."""
        x, y = self.cell_origin(k)
        return x + t * (self.tile_w + GAP), y + NAME_H


def sheet_layout(n_cells: int, aspect: float) -> Layout:
    """The layout of ``n_cells`` cells whose tiles have height / width ``aspect``.

    Tiles are ``TILE_W`` wide (narrower only if the sheet would exceed ``MAX_SIDE``), cells
    in as few columns as keep both sides within ``MAX_SIDE``.
    """
    aspect = float(np.clip(aspect, 0.25, 4.0))
    n = max(n_cells, 1)
    tile_w = TILE_W
    while True:
        tile_h = max(1, round(tile_w * aspect))
        cell_w = TILES * tile_w + (TILES - 1) * GAP
        cell_h = NAME_H + tile_h
        for columns in range(1, n + 1):
            rows = math.ceil(n / columns)
            width = max(
                2 * PAD + columns * cell_w + (columns - 1) * CELL_GAP,
                2 * PAD + TEXT_W + CLOUD_W,
            )
            height = 2 * PAD + HEADER_H + rows * cell_h + (rows - 1) * CELL_GAP
            if width > MAX_SIDE:
                break
            if height <= MAX_SIDE:
                return Layout(columns, rows, tile_w, tile_h, width, height)
        if tile_w <= 16:  # thousands of photos: the sheet grows beyond MAX_SIDE
            return Layout(columns, rows, tile_w, tile_h, width, height)
        tile_w = max(16, int(tile_w * 0.8))


# ---- tiles -----------------------------------------------------------------------------------
def _fit(image: np.ndarray, w: int, h: int) -> np.ndarray:
    """``image`` scaled to fit a ``w x h`` tile (aspect kept), centred on the background."""
    tile = np.empty((h, w, 3), dtype=np.uint8)
    tile[:] = BACKGROUND
    ih, iw = image.shape[:2]
    s = min(w / iw, h / ih)
    nw, nh = max(1, round(iw * s)), max(1, round(ih * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST
    small = cv2.resize(image, (nw, nh), interpolation=interp)
    x0, y0 = (w - nw) // 2, (h - nh) // 2
    tile[y0 : y0 + nh, x0 : x0 + nw] = small
    return tile


def _label(tile: np.ndarray, text: str) -> None:
    """Write ``text`` on a dark strip at the tile's bottom-left (in place)."""
    (tw, th), base = cv2.getTextSize(text, _FONT, 0.35, 1)
    h = tile.shape[0]
    y0 = max(0, h - th - base - 4)
    tile[y0:, : min(tile.shape[1], tw + 6)] = (tile[y0:, : tw + 6] * 0.35).astype(np.uint8)
    cv2.putText(tile, text, (3, h - base - 2), _FONT, 0.35, TEXT, 1, cv2.LINE_AA)


def _clip_text(text: str, scale: float, width: int) -> str:
    """``text`` cut (with "...") to at most ``width`` pixels in the sheet's font."""
    if cv2.getTextSize(text, _FONT, scale, 1)[0][0] <= width:
        return text
    while text and cv2.getTextSize(text + "...", _FONT, scale, 1)[0][0] > width:
        text = text[:-1]
    return text + "..."


def _message_tile(w: int, h: int, text: str, colour=RED) -> np.ndarray:
    tile = np.empty((h, w, 3), dtype=np.uint8)
    tile[:] = colour
    (tw, th), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
    cv2.putText(
        tile, text, (max(2, (w - tw) // 2), (h + th) // 2), _FONT, 0.45, TEXT, 1, cv2.LINE_AA
    )
    return tile


def read_thumbnail(path: Path, width: int, size: tuple[int, int] | None = None) -> np.ndarray:
    """(h, w, 3) uint8 RGB of a photo, decoded at 1/2, 1/4 or 1/8 of its size when that is
    still at least ``width`` wide (JPEG decodes that much faster); ``size`` = its (W, H)."""
    if size is None:
        size = image_size(path)
    factor = 1
    while factor < 8 and size[0] / (2 * factor) >= width:
        factor *= 2
    flags = {
        1: cv2.IMREAD_COLOR,
        2: cv2.IMREAD_REDUCED_COLOR_2,
        4: cv2.IMREAD_REDUCED_COLOR_4,
        8: cv2.IMREAD_REDUCED_COLOR_8,
    }[factor]
    image = cv2.imread(str(path), flags)
    if image is None:
        return read_image(path)  # formats OpenCV cannot read: full decode
    return np.ascontiguousarray(image[:, :, ::-1])


def _read_png(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if image is None else np.ascontiguousarray(image[:, :, ::-1])


def _depth_tiles(work_dir: Path, view: View) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(depth, confidence) pictures of a view: the depth stage's PNGs, or made from its PFMs."""
    depth_dir = work_dir / "depth"
    depth = _read_png(depth_dir / f"{view.name}.png")
    conf = _read_png(depth_dir / f"{view.name}_conf.png")
    if depth is None or conf is None:
        from .core.errors import RaymvsError
        from .io.pfm import read_pfm
        from .mvs.depth import confidence_to_rgb
        from .viz.colormaps import colorize_depth

        try:
            if depth is None:
                lo, hi = view.depth_min, view.depth_max
                rng = (lo, hi) if 0 < lo < hi else (None, None)
                depth = colorize_depth(read_pfm(depth_dir / f"{view.name}.pfm"), None, *rng)
            if conf is None:
                conf = confidence_to_rgb(read_pfm(depth_dir / f"{view.name}_conf.pfm"))
        except RaymvsError:
            pass
    return depth, conf


def _cloud_picture(
    cloud: Mapping[str, np.ndarray] | None, views: Sequence[View], seed: int = 0
) -> np.ndarray:
    """The cloud as ``raymvs view --png`` draws it (from the photos' side), CLOUD_W x CLOUD_H."""
    from .viz.camera import auto_camera
    from .viz.render import render_points

    if cloud is None or len(cloud["xyz"]) == 0:
        return _message_tile(CLOUD_W, CLOUD_H, "no points", BACKGROUND)
    xyz, rgb, normals = cloud["xyz"], cloud.get("rgb"), cloud.get("normals")
    if len(xyz) > MAX_POINTS:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), MAX_POINTS, replace=False))
        xyz = xyz[keep]
        rgb = None if rgb is None else rgb[keep]
        normals = None if normals is None else normals[keep]
    centres = ups = forwards = None
    if views:
        R = np.stack([v.R for v in views])
        centres = np.stack([v.center for v in views])
        ups, forwards = -R[:, 1], R[:, 2]
    camera = auto_camera(
        xyz,
        CLOUD_W,
        CLOUD_H,
        normals=normals,
        cam_centres=centres,
        cam_ups=ups,
        cam_forwards=forwards,
    )
    return render_points(xyz, camera, rgb=rgb, normals=normals, max_radius=3)


# ---- the sheet -------------------------------------------------------------------------------
def make_report(
    work_dir: str | os.PathLike,
    views: Sequence[View],
    points_per_view: Mapping[str, int],
    unregistered: Mapping[str, Path] | None = None,
    cloud: Mapping[str, np.ndarray] | None = None,
    lines: Sequence[str] = (),
    masks: Mapping[str, Path] | None = None,
    out: str | os.PathLike | None = None,
) -> Path:
    """Write the contact sheet (module docstring) atomically and return its path.

    Args:
        work_dir: the run's work folder (``depth/``, ``masks/`` are read from it).
        views: the views, as the pipeline ran them.
        points_per_view: ``{view name: fused points}``; views missing here had no depth map.
        unregistered: ``{image name: photo file}`` of the photos SfM did not register.
        cloud: ``{"xyz": (N, 3), "rgb": (N, 3) uint8, "normals": (N, 3)}`` (optional keys
            but xyz), e.g. ``io.ply.read_ply`` of the output; None: no picture.
        lines: summary text, one line each, under the title.
        masks: ``{view name: view mask PNG}`` (``work/input_masks``) to darken masked pixels.
        out: the PNG (default ``work_dir/report.png``).
    """
    work_dir = Path(work_dir)
    out = Path(out) if out is not None else work_dir / "report.png"
    unregistered = dict(unregistered or {})
    masks = masks or {}
    entries: list[tuple[str, View | None, Path | None]] = [(v.name, v, v.image_path) for v in views]
    entries += [(name, None, path) for name, path in unregistered.items()]
    entries.sort(key=lambda e: e[0])
    aspects = [v.height / v.width for v in views] or [0.75]
    layout = sheet_layout(len(entries), float(np.median(aspects)))
    sheet = np.empty((layout.height, layout.width, 3), dtype=np.uint8)
    sheet[:] = BACKGROUND
    tw, th = layout.tile_w, layout.tile_h

    # header: text on the left, the cloud on the right
    y = PAD + 22
    for k, text in enumerate(lines):
        scale = 0.6 if k == 0 else 0.45
        text = _clip_text(text, scale, layout.width - 3 * PAD - CLOUD_W)
        cv2.putText(sheet, text, (PAD, y), _FONT, scale, TEXT, 1, cv2.LINE_AA)
        y += 26 if k == 0 else 20
    x0 = layout.width - PAD - CLOUD_W
    sheet[PAD : PAD + CLOUD_H, x0 : x0 + CLOUD_W] = _cloud_picture(cloud, views)

    for k, (name, view, photo) in enumerate(entries):
        cx, cy = layout.cell_origin(k)
        n_points = points_per_view.get(name)
        caption = name if view is None else f"{name}: {n_points or 0:,} points"
        if view is not None and n_points is None:
            caption = f"{name}: no depth map"
        cv2.putText(sheet, caption, (cx, cy + 13), _FONT, 0.4, TEXT, 1, cv2.LINE_AA)
        tiles: list[np.ndarray] = []
        picture = None
        if photo is not None and Path(photo).is_file():
            size = None if view is None else (view.width, view.height)
            picture = read_thumbnail(Path(photo), tw, size)
            if view is not None and view.name in masks:
                from .io.masks import read_mask, resize_mask

                keep = resize_mask(read_mask(masks[view.name]), *picture.shape[1::-1])
                picture = np.where(keep[..., None], picture, picture // 4).astype(np.uint8)
        photo_tile = (
            _fit(picture, tw, th) if picture is not None else _message_tile(tw, th, "no photo")
        )
        _label(photo_tile, "photo (masked)" if view is not None and view.name in masks else "photo")
        tiles.append(photo_tile)
        if view is None:
            tiles.append(_message_tile(tw, th, "not registered"))
        elif n_points is None:
            tiles.append(_message_tile(tw, th, "no depth map"))
        else:
            depth, conf = _depth_tiles(work_dir, view)
            kept = _read_png(work_dir / "masks" / f"{view.name}_mask.png")
            for picture, label in ((depth, "depth"), (conf, "confidence"), (kept, "kept")):
                tile = _fit(picture, tw, th) if picture is not None else _message_tile(tw, th, "-")
                _label(tile, label)
                tiles.append(tile)
        for t, tile in enumerate(tiles):
            x, y = layout.tile_origin(k, t)
            sheet[y : y + th, x : x + tw] = tile
        if view is not None and not n_points:  # no point from this view: a red frame
            x1, y1 = cx + layout.cell_w - 1, cy + layout.cell_h - 1
            cv2.rectangle(sheet, (cx, cy + NAME_H - 2), (x1, y1), RED, 2)
    write_image(out, sheet)
    log.info("wrote %s (%dx%d, %d photos)", out, layout.width, layout.height, len(entries))
    return out


def report_lines(prepared: PreparedViews, masks_dir, video, images_dir) -> list[str]:
    """The contact sheet's summary lines on the cameras, masks and video."""
    lines = []
    if prepared.source == "sfm":
        n = len(prepared.registered) + len(prepared.unregistered)
        lines.append(f"cameras: SfM, {len(prepared.registered)} of {n} photos registered")
    else:
        lines.append(f"cameras: {prepared.source}")
    if prepared.unregistered:
        shown = ", ".join(prepared.unregistered[:4])
        more = (
            f" and {len(prepared.unregistered) - 4} more" if len(prepared.unregistered) > 4 else ""
        )
        lines.append(f"not registered: {shown}{more}")
    if prepared.skipped:
        lines.append(f"unreadable: {len(prepared.skipped)} photo(s)")
    if masks_dir is not None:
        lines.append(f"masks: {masks_dir}")
    if video is not None:
        n_frames = len(list(Path(images_dir).glob("frame_*.jpg")))
        lines.append(f"video: {Path(video).name}, {n_frames} frames")
    return lines


def write_report(work_dir, prepared, images_dir, points_per_view, cloud_ply, lines) -> Path | None:
    """``work/report.png`` (:func:`make_report`); None, with a warning, when
    it cannot be made (the cloud is written by then: a failed report does not fail the run)."""
    from .io.ply import read_ply

    unregistered = {}
    if images_dir is not None:
        unregistered = {name: Path(images_dir) / name for name in prepared.unregistered}
    try:
        cloud = read_ply(cloud_ply) if cloud_ply is not None else None
        return make_report(
            work_dir,
            prepared.views,
            points_per_view,
            unregistered,
            cloud,
            lines,
            prepared.masks,
        )
    except (RaymvsError, ValueError, cv2.error) as exc:
        log.warning("no report.png: %s", exc)
        return None
