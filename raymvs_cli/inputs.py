"""What a reconstruction starts from, checked before any long work.

:class:`Inputs` names the photos (a folder or a video), or the cameras of an existing COLMAP
model or MVSNet scene, and the optional masks; :func:`check_inputs` rejects bad combinations
with one line each, and :func:`check_writable` an output that cannot be written, so a run never
fails after minutes of SfM for a reason known at the start.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .core.errors import RaymvsError
from .io.images import IMAGE_EXTENSIONS, list_images
from .io.masks import check_masks


@dataclass(frozen=True)
class Inputs:
    """The inputs of a reconstruction: exactly one source of cameras.

    Attributes:
        images: folder of photos (sub-folders allowed; with ``colmap_model``, the model's
            photos), or a video whose sharpest frames become the photos; None with
            ``mvsnet_scene``.
        colmap_model: an existing COLMAP model (text or binary): its cameras instead of SfM.
        mvsnet_scene: an MVSNet scene (images/, cams/, pair.txt): its cameras and pairs.
        masks: one mask per photo (:mod:`raymvs_cli.io.masks`): masked pixels get no SfM
            features and no depth, so they are never fused.
        fps: with a video, the sharpest frame of every 1/fps seconds is kept...
        max_frames: ...and at most this many frames, evenly spread.
    """

    images: Path | None = None
    colmap_model: Path | None = None
    mvsnet_scene: Path | None = None
    masks: Path | None = None
    fps: float = 2.0
    max_frames: int = 200

    @property
    def video(self) -> Path | None:
        """The clip, when ``images`` is a file (a video) rather than a folder."""
        return self.images if self.images is not None and self.images.is_file() else None

    @property
    def photos(self) -> Path | None:
        """The photo folder, when ``images`` is one (not a video)."""
        return None if self.video is not None else self.images


def check_inputs(inputs: Inputs) -> dict[str, Path] | None:
    """Check ``inputs`` and read the masks; ``{image name: mask file}`` or None without masks.

    Raises:
        RaymvsError: one line naming the problem (a single photo instead of a folder, a file
            that is not a video, a video with a COLMAP model or masks, bad frame settings, bad
            masks).
    """
    from .io.video import MIN_FRAMES, check_video, is_video

    video = inputs.video
    if video is not None:
        if video.suffix.lower() in IMAGE_EXTENSIONS:
            raise RaymvsError(f"{video}: a single photo; IMAGES is a folder of photos or a video")
        if not is_video(video):
            raise RaymvsError(f"{video}: not a video")
        if inputs.colmap_model is not None:
            raise RaymvsError(f"{video}: a video cannot be used with a COLMAP model")
        if inputs.masks is not None:
            raise RaymvsError(
                f"{video}: masks cannot be used with a video (there are no photo names "
                "to match them to)"
            )
        if not inputs.fps > 0:
            raise RaymvsError(f"fps must be positive, got {inputs.fps:g}")
        if inputs.max_frames < MIN_FRAMES:
            raise RaymvsError(f"max_frames must be at least {MIN_FRAMES}, got {inputs.max_frames}")
        check_video(video)
    if inputs.masks is None:
        return None
    return input_masks(inputs.photos, inputs.masks, inputs.colmap_model, inputs.mvsnet_scene)


def check_writable(path: str | os.PathLike, what: str, is_dir: bool = False) -> None:
    """Raise RaymvsError now if ``path`` (a file, or a folder with ``is_dir``) cannot be written.

    Creates nothing: the first existing ancestor must be a writable folder.
    """
    path = Path(path)
    if path.exists():
        if is_dir and not path.is_dir():
            raise RaymvsError(f"{path}: {what} exists and is not a folder")
        if not is_dir and path.is_dir():
            raise RaymvsError(f"{path}: {what} is a folder, expected a file path")
    parent = path if is_dir and path.is_dir() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RaymvsError(f"{path}: cannot write the {what} ({parent} is not a folder)")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".raymvs-write-test-"):
            pass
    except OSError as exc:
        raise RaymvsError(
            f"{path}: cannot write the {what} ({parent}: {exc.strerror or exc})"
        ) from None


def _inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def input_masks(
    images_dir: str | os.PathLike | None,
    masks_dir: str | os.PathLike,
    colmap_model: str | os.PathLike | None = None,
    mvsnet_scene: str | os.PathLike | None = None,
) -> dict[str, Path]:
    """``{image name: mask file}`` for the photos a run would use, each mask read and checked
    (``io.masks.check_masks``), before any work.

    Image names are relative to the photo folder (an MVSNet scene's ``images/``): the photos
    SfM lists, a COLMAP model's registered images, or a scene's photos.
    Raises:
        RaymvsError: see ``io.masks.check_masks``; also a masks folder inside the photo folder
            (whose photos are searched recursively).
    """
    masks_dir = Path(masks_dir)
    if mvsnet_scene is not None:
        folder = Path(mvsnet_scene) / "images"
        photos = {}
        if folder.is_dir():
            photos = {p.name: p for p in list_images(folder) if p.stem.isdigit()}
    else:
        from . import sfm

        if images_dir is None:
            raise RaymvsError("an image folder is needed (or an MVSNet scene)")
        folder = Path(images_dir)
        if colmap_model is not None:
            names = sfm.registered_image_names(colmap_model)
            photos = {name: folder / name for name in names}
        else:
            photos = sfm.list_photos(folder)
    if masks_dir.is_dir() and folder.is_dir():
        if masks_dir.resolve() == folder.resolve():
            raise RaymvsError(f"{masks_dir}: the masks folder is the photo folder; use another")
        if mvsnet_scene is None and _inside(masks_dir, folder):
            raise RaymvsError(
                f"{masks_dir}: the masks folder is inside the photo folder {folder}, whose "
                "images SfM searches recursively; move it out"
            )
    return check_masks(masks_dir, photos)
