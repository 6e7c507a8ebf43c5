"""Shipped default weights and the loader for any RayMVSNet checkpoint.

A weights file is a ``torch.save`` dict: ``{"model": state_dict, "model_config": dict,
"meta": dict}`` (``raymvs train`` checkpoints add optimizer and schedule state, which is ignored
here). Files load with ``weights_only=True`` and ``strict=True``; nothing from a file is evaluated.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch

from ..core.errors import RaymvsError
from ..io.atomic import atomic_save_torch
from ..models.config import ModelConfig
from ..models.raymvsnet import RayMVSNet

logger = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_WEIGHTS = WEIGHTS_DIR / "raymvsnet_default.pt"


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """ "auto" -> cuda if available else cpu; "cuda" without a GPU is an error."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RaymvsError("--device cuda requested but no CUDA GPU is available")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise RaymvsError(f"unknown device {device!r} (use auto, cpu or cuda)")
    return torch.device(device)


def read_weights_file(path: str | Path) -> dict[str, Any]:
    """Load and validate the dict of a weights/checkpoint file (RaymvsError if unusable)."""
    path = Path(path)
    if not path.is_file():
        raise RaymvsError(f"{path}: weights file not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RaymvsError(f"{path}: not a readable raymvs weights file ({reason})") from None
    if not isinstance(data, dict) or "model" not in data or "model_config" not in data:
        raise RaymvsError(f"{path}: not a raymvs weights file (no model / model_config entries)")
    return data


def load_weights(
    path: str | Path | None = None, device: str | torch.device = "cpu"
) -> tuple[RayMVSNet, dict[str, Any]]:
    """Build a RayMVSNet from a weights file (None = the shipped default) in eval mode.

    Returns (model, meta). Raises RaymvsError for a missing, corrupt or incompatible file.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    data = read_weights_file(path)
    try:
        config = ModelConfig.from_dict(dict(data["model_config"]))
    except (TypeError, ValueError) as exc:
        raise RaymvsError(f"{path}: invalid model_config ({exc})") from None
    model = RayMVSNet(config)
    try:
        model.load_state_dict(data["model"], strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise RaymvsError(f"{path}: weights do not match the model ({first})") from None
    model.to(resolve_device(device)).eval()
    meta = dict(data.get("meta", {}))
    meta.setdefault("path", str(path))
    return model, meta


def export_weights(path: str | Path, model: RayMVSNet, meta: dict[str, Any]) -> None:
    """Write a compact inference-only weights file (state dict + config + metadata), atomically."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    # plain JSON types only, so that the file loads with weights_only=True
    meta = json.loads(json.dumps(dict(meta), default=str))
    atomic_save_torch(path, {"model": state, "model_config": model.config.to_dict(), "meta": meta})
