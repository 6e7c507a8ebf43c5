"""The depth stage's predictor: RayMVSNet weights bound to the configuration's inference options.

A predictor is ``predict_depth`` (:mod:`raymvs_cli.mvs.inference`) with a loaded model and the
keywords a configuration gives (:func:`predictor_options`). Executors receive a
:data:`~raymvs_cli.mvs.executors.PredictorFactory` (``device -> predictor``) so that a
distributed executor's workers each build their own once (:func:`predictor_factory`).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from pathlib import Path
from typing import Any

from ..config import ReconstructConfig
from .depth import Predictor
from .executors import PredictorFactory, Timer, no_timer, supplied_predictor

log = logging.getLogger(__name__)


def default_predictor(weights: str | os.PathLike | None, device: str, **options: Any) -> Predictor:
    """:func:`model_predictor` of the model of ``weights`` (None = shipped default weights)."""
    from ..weights import load_weights

    model, meta = load_weights(weights, device)
    log.info("weights: %s", meta.get("path", weights))
    return model_predictor(model, **options)


def model_predictor(model: Any, **options: Any) -> Predictor:
    """``predict_depth`` bound to a loaded model and to ``options`` (``predict_depth`` keywords,
    see :func:`predictor_options`), with a feature cache: each image's 2D U-Net features are
    computed once, not once per reference view it serves (as reference or source). The
    predictor runs a copy of the model with its batch norms folded into the convolutions
    (``inference.fold_batch_norms``: the same function, faster)."""
    from ..native import kernels as native
    from .feature_cache import FeatureCache
    from .inference import fold_batch_norms, predict_depth

    native.compile_mode()  # a bad RAYMVS_COMPILE is an error before any work
    return functools.partial(
        predict_depth, fold_batch_norms(model), feature_cache=FeatureCache(), **options
    )


def weights_digest(weights: str | os.PathLike | None) -> str:
    """SHA-256 (16 hex digits) of a weights file (None = the shipped weights): the identity
    under which depth maps are cached."""
    from ..weights import DEFAULT_WEIGHTS

    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def ray_gate(config: ReconstructConfig) -> float:
    """Coarse confidence below which the depth stage skips the ray stage: ``ray_min_confidence``
    or, unset, the confidence filter's threshold (no pixel that could pass it is skipped)."""
    gate = config.depth.ray_min_confidence
    return config.filter.conf_threshold if gate is None else gate


def predictor_options(config: ReconstructConfig) -> dict[str, Any]:
    """The ``predict_depth`` keywords of a configuration, the one place they are made (used by
    ``reconstruct`` and ``raymvs depth``): the coarse-confidence gate, the ray-stage stride, the
    depth planes' spacing and number, the network's photo search, and the NCC refinement."""
    options: dict[str, Any] = {
        "min_confidence": ray_gate(config),
        "ray_stride": config.depth.ray_stride,
        "depth_spacing": config.depth.depth_spacing,
        "use_photo": config.depth.photo_search,
    }
    if config.depth.depth_planes:
        options["num_depth"] = config.depth.depth_planes
    ncc = config.depth.ncc_options()
    if ncc is not None:
        options["ncc"] = ncc.to_dict()
    return options


def resolve_device(device: str) -> str:
    """ "auto" -> "cuda" if available else "cpu" (RaymvsError for cuda without a GPU)."""
    from ..weights import resolve_device as _resolve

    return str(_resolve(device))


def predictor_factory(
    config: ReconstructConfig,
    weights: str | os.PathLike | None,
    device: str,
    local: bool,
    predictor: Predictor | None = None,
    timer: Timer = no_timer,
) -> tuple[PredictorFactory, dict[str, Any]]:
    """The depth stage's predictor factory and the predictor's identity (cache fingerprint).

    Args:
        config: the run's configuration (its inference options, :func:`predictor_options`).
        weights: weights file (None = shipped).
        device: resolved device of a local run.
        local: the depth tasks run in this process: the weights load here, now (timed as
            "load weights"); otherwise each worker loads them, and a bad file is an error
            here before any work.
        predictor: a predictor supplied by the caller (tests, custom models): used as is.
    """
    if predictor is not None:
        return functools.partial(supplied_predictor, predictor), {
            "predictor": "supplied by the caller"
        }
    options = predictor_options(config)
    if local:
        with timer("load weights"):
            built = default_predictor(weights, device, **options)
        factory = functools.partial(supplied_predictor, built)
    else:
        from ..weights import read_weights_file

        if weights is not None:
            read_weights_file(weights)
            weights = Path(weights).resolve()  # the workers' current folder is not ours
        factory = functools.partial(default_predictor, weights, **options)
    return factory, {"weights_sha256": weights_digest(weights), **options}
