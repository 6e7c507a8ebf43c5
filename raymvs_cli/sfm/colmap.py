"""pycolmap plumbing shared by the SfM modules: COLMAP's log, the device, models and databases.

Importing this module imports pycolmap, which installs glog's failure-signal handler (it takes
SIGTERM over); :func:`raymvs_cli.core.signals.reclaim` puts a running command's handlers back.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pycolmap

from ..core.errors import RaymvsError
from ..core.signals import reclaim

reclaim()  # importing pycolmap installed glog's SIGTERM handler: a running command takes it back

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
CAMERA_MODES = {
    "per_image": pycolmap.CameraMode.PER_IMAGE,
    "per_folder": pycolmap.CameraMode.PER_FOLDER,
    "single": pycolmap.CameraMode.SINGLE,
}


@contextmanager
def colmap_log(log_base: Path) -> Iterator[None]:
    """Send COLMAP's glog output to ``{log_base}<time>.log`` instead of the terminal."""
    lg = pycolmap.logging
    saved = (lg.logtostderr, lg.alsologtostderr, lg.stderrthreshold)
    log_base.parent.mkdir(parents=True, exist_ok=True)
    lg.logtostderr = False
    lg.alsologtostderr = False
    lg.stderrthreshold = 3  # only FATAL reaches the terminal
    lg.set_log_destination(lg.INFO, str(log_base))
    for level in (lg.WARNING, lg.ERROR, lg.FATAL):
        lg.set_log_destination(level, "")  # everything is in the INFO file already
    try:
        yield
    finally:
        lg.set_log_destination(lg.INFO, "")
        lg.logtostderr, lg.alsologtostderr, lg.stderrthreshold = saved


def colmap_device(device: str):
    """``pycolmap.Device`` of "auto", "cpu" or "cuda" (CUDA only where pycolmap has it)."""
    if device == "cuda" or (device == "auto" and pycolmap.has_cuda):
        return pycolmap.Device.cuda if pycolmap.has_cuda else pycolmap.Device.cpu
    return pycolmap.Device.cpu


def accessor(value):
    """The value of a pycolmap accessor: some are properties in one pycolmap version and
    methods in another."""
    return value() if callable(value) else value


def num_registered(rec) -> int:
    """Images with a pose in a ``pycolmap.Reconstruction``."""
    return int(rec.num_reg_images())


def posed_images(rec) -> list:
    """The images of ``rec`` with a pose, sorted by name."""
    posed = (img for img in rec.images.values() if accessor(img.has_pose))
    return sorted(posed, key=lambda img: img.name)


def read_model(model_dir: Path):
    """``pycolmap.Reconstruction`` of a model folder (RaymvsError if unreadable)."""
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises ValueError / RuntimeError
        raise RaymvsError(f"{model_dir}: cannot read COLMAP model ({exc})") from exc


@contextmanager
def open_database(database: str | os.PathLike) -> Iterator:
    """A ``pycolmap.Database`` (created if missing), closed when the block ends."""
    db = pycolmap.Database.open(str(database))
    try:
        yield db
    finally:
        db.close()


def image_ids(database: str | os.PathLike) -> dict[str, int]:
    """``{image name: image id}`` of a database."""
    with open_database(database) as db:
        return {img.name: int(img.image_id) for img in db.read_all_images()}
