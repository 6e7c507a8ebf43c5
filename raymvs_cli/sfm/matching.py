"""Features and matches: SIFT extraction into COLMAP's database, pair selection, matching.

Native stages (:mod:`raymvs_cli.sfm.native` runs them in a child process):

- :func:`extract_features`: SIFT on the CPU (or pycolmap's CUDA), images capped at
  ``max_image_size``; with masks, none where a photo's mask is zero (COLMAP reads
  ``masks/NAME.png`` for photo ``NAME``). Images enter the database in name order.
- :func:`match_images`: the pairs of :func:`pairing` (exhaustive, retrieval: each photo with
  its most similar photos by :mod:`raymvs_cli.sfm.retrieval`, the pairs in ``match_pairs.txt``;
  or sequential) matched and verified by COLMAP, without guidance (guided re-matching is
  :mod:`raymvs_cli.sfm.guided_matching`'s). With a seed each pair's RANSAC is seeded.

``config`` is an :class:`~raymvs_cli.config.SfMConfig` or any object with its attributes (the
child process gets them as a namespace).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from ..core.progress import ProgressFn, no_progress
from ..core.threads import colmap_threads
from ..io.atomic import atomic_write_text
from .colmap import CAMERA_MODES, colmap_device, image_ids, open_database
from .retrieval import retrieval_pairs

if TYPE_CHECKING:
    from ..config import SfMConfig

log = logging.getLogger(__name__)

GUIDED_RECORDS = ("none", "all", "unregistered")
"""``matches.done``'s ``guided``: which pairs ran guided (none, all, those of unregistered
images)."""


def extract_features(
    database: str | os.PathLike,
    images_dir: str | os.PathLike,
    names: list[str],
    config: SfMConfig,
    device: str = "cpu",
    mask_dir: str | os.PathLike | None = None,
) -> None:
    """SIFT features of ``names`` (relative to ``images_dir``) into a new ``database``; with
    ``mask_dir``, none where ``mask_dir/NAME.png`` is black."""
    dev = colmap_device(device)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    if mask_dir is not None:  # mask of image NAME: mask_dir/NAME.png, black = no features
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = colmap_threads(config.num_threads)
    extraction.use_gpu = dev == pycolmap.Device.cuda
    extraction.sift.max_num_features = config.max_num_features
    # images enter the database in name order first: the extractor's threads would otherwise
    # number them as they finish, and the mapper's choices depend on the image ids
    pycolmap.Database.open(str(database)).close()
    pycolmap.import_images(
        str(database),
        str(images_dir),
        CAMERA_MODES[config.camera_mode],
        image_names=names,
        options=reader,
    )
    pycolmap.extract_features(
        str(database),
        str(images_dir),
        image_names=names,
        camera_mode=CAMERA_MODES[config.camera_mode],
        reader_options=reader,
        extraction_options=extraction,
        device=dev,
    )


def pairing(config: SfMConfig, names: list[str]) -> str:
    """The pairing of the first matching pass: ``exhaustive``, ``retrieval`` or
    ``sequential`` (``config.pairing``, resolved when ``auto``; retrieval falls back when a
    name cannot go into COLMAP's pair list)."""
    n, mode = len(names), config.pairing
    if mode == "auto":
        if n > config.exhaustive_max_images:
            mode = "sequential"
        else:
            mode = "retrieval" if n >= config.retrieval_min_images else "exhaustive"
    if mode == "retrieval" and not listable(names):
        mode = "exhaustive" if n <= config.exhaustive_max_images else "sequential"
        log.warning("image names with spaces cannot go into a pair list: %s matching", mode)
    return mode


def listable(names: list[str]) -> bool:
    """Whether COLMAP's pair-list reader (one ``NAME1 NAME2`` per line, ``#`` comments) can
    name these images."""
    return not any(any(c.isspace() for c in n) or n.startswith("#") for n in names)


def write_pairs(path: Path, names: list[str], pairs: list[tuple[int, int]]) -> Path:
    """COLMAP's pair list of index ``pairs`` into ``names``."""
    atomic_write_text(path, "".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    return path


def select_retrieval_pairs(
    database: str | os.PathLike, names: list[str], config: SfMConfig
) -> list[tuple[int, int]]:
    """Retrieval pairs (:func:`retrieval.retrieval_pairs`) of ``names`` (indices into it) from
    the SIFT descriptors in the database."""
    ids = image_ids(database)
    with open_database(database) as db:
        pairs, _ = retrieval_pairs(
            len(names),
            lambda i: np.asarray(db.read_descriptors(ids[names[i]]).data),
            config.retrieval_neighbors,
            config.retrieval_sequential,
            num_words=config.retrieval_words,
            seed=max(config.seed, 0),
        )
    return pairs


def colmap_match(
    database: str | os.PathLike,
    mode: str,
    config: SfMConfig,
    device: str = "cpu",
    pairs_path: str | os.PathLike | None = None,
) -> None:
    """One COLMAP matching and verification pass, unguided: ``exhaustive``, ``sequential``, or
    ``retrieval`` / ``pairs`` (the pair list at ``pairs_path``)."""
    dev = colmap_device(device)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = colmap_threads(config.num_threads)
    matching.use_gpu = dev == pycolmap.Device.cuda
    matching.guided_matching = False
    verification = pycolmap.TwoViewGeometryOptions()
    if config.seed >= 0:  # each pair's RANSAC seeded: the same matches whatever the threads
        verification.ransac.random_seed = config.seed
    common = dict(matching_options=matching, verification_options=verification, device=dev)
    if mode == "exhaustive":
        pycolmap.match_exhaustive(str(database), **common)
    elif mode == "sequential":
        options = pycolmap.SequentialPairingOptions()
        options.overlap = config.sequential_overlap
        options.quadratic_overlap = True
        pycolmap.match_sequential(str(database), pairing_options=options, **common)
    else:
        options = pycolmap.ImportedPairingOptions()
        options.match_list_path = str(pairs_path)
        pycolmap.match_image_pairs(str(database), pairing_options=options, **common)


def match_images(
    database: str | os.PathLike,
    sfm_dir: str | os.PathLike,
    names: list[str],
    config: SfMConfig,
    device: str = "cpu",
    progress: ProgressFn = no_progress,
) -> str:
    """Match afresh (earlier matches and verifications are cleared) the pairs of
    :func:`pairing`; returns the pairing used."""
    with open_database(database) as db:
        db.clear_matches()
        db.clear_two_view_geometries()
    mode = pairing(config, names)
    pairs_path = None
    if mode == "retrieval":
        task = f"SfM: selecting pairs by retrieval ({len(names)} images)"
        progress(task, 0, None)
        pairs = select_retrieval_pairs(database, names, config)
        pairs_path = write_pairs(Path(sfm_dir) / "match_pairs.txt", names, pairs)
        progress(task, 1, 1)
        log.info("SfM: %d retrieval pairs of %d images", len(pairs), len(names))
    progress("SfM: matching", 0, None)
    colmap_match(database, mode, config, device, pairs_path)
    progress("SfM: matching", 1, 1)
    return mode
