"""Training configuration: one frozen :class:`~raymvs_cli.core.settings.Settings` dataclass.

``TrainConfig.from_dict`` reads the ``[train]`` table of a TOML file or a run folder's
``config.json`` (lists become tuples, the nested ``loss`` table becomes :class:`LossWeights`);
``cfg.with_overrides(...)`` / ``cfg.with_settings(["KEY=VALUE", ...])`` derive variants. Unknown
names and bad values raise one-line ``ValueError``\\ s listing the valid ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from ..core.settings import Settings
from ..models.losses import LossWeights

logger = logging.getLogger(__name__)

FREEZABLE: dict[str, tuple[str, ...]] = {
    "features": ("feature_net",),
    "coarse": ("cost_volume", "unet3d"),
    "ray": ("epipolar_transformer", "ray_field"),
}
"""Parts of RayMVSNet that ``TrainConfig.freeze`` can keep fixed -> their submodules."""

PRECISIONS = ("bf16", "fp32")


@dataclass(frozen=True)
class TrainConfig(Settings):
    """Training hyper-parameters (paper values where it gives them)."""

    epochs: int = 10
    """Number of epochs."""
    steps_per_epoch: int | None = None
    """Optimizer steps per epoch (None: one pass over the training samples)."""
    batch_size: int = 2
    """Samples per step."""
    lr: float = 5e-4
    """Initial Adam learning rate (paper: 5e-4)."""
    lr_decay: float = 0.9
    """Multiplicative decay (paper: 0.9) ..."""
    lr_decay_every: int = 2
    """... every this many epochs (paper: 2)."""
    warmup_steps: int = 100
    """Linear learning-rate warm-up at the very start."""
    views: int = 3
    """Views per sample: reference + sources (paper: 3 for training)."""
    crop: tuple[int, int] = (256, 320)
    """(H, W) training crop."""
    downscale_prob: float = 0.5
    """Probability that a training sample is the whole image downscaled (by 2 or 4) to the crop
    instead of a native-resolution crop. Inference runs at native resolution, so a high value
    trains the network on disparities smaller than it will see."""
    val_crop: tuple[int, int] | None = None
    """(H, W) of the validation samples (None: ``crop``). The image size (e.g. 512 x 640)
    validates on whole native-resolution images, which is what inference sees; a smaller crop
    validates on the whole image downscaled to it (or a centre crop)."""
    src_pool: int = 5
    """Sources are drawn at random among the best this-many views of pair.txt."""
    rays_per_sample: int = 1024
    """Reference rays supervised per sample by the ray stage."""
    edge_weight: float = 4.0
    """Extra sampling weight of rays at GT depth edges."""
    hard_weight: float = 4.0
    """Extra sampling weight of rays whose coarse depth is more than 2 intervals off."""
    coarse_noise: float = 0.5
    """Std of the Gaussian noise on the coarse depth, in coarse intervals (paper section 4.4)."""
    teacher_fraction: float = 0.5
    """Fraction of training rays sampled around the GT depth (offset uniformly within +-0.9
    delta) instead of the coarse depth: the ray stage learns to find the zero crossing anywhere
    in its range from the first step, without waiting for the coarse stage to converge."""
    loss: LossWeights = field(default_factory=LossWeights)
    """Loss weights."""
    grad_clip: float = 5.0
    """Gradient-norm clip."""
    precision: str = "bf16"
    """"bf16" autocast (fp32 master weights) or "fp32". The geometry (plane sweep, cost-volume
    variance, ray points and their projections) runs in float32 either way."""
    seed: int = 0
    """Seed of the sample order, augmentation and ray sampling."""
    device: str = "auto"
    """"auto", "cpu" or "cuda"."""
    workers: int = 1
    """DataLoader worker processes."""
    val_samples: int = 32
    """Validation samples per epoch (held-out scenes)."""
    val_rays: int = 4096
    """Rays per validation sample (a fixed random subset: unbiased per-pixel metrics)."""
    val_abs_thresholds: tuple[float, ...] = ()
    """Absolute error thresholds in scene units for validation (DTU: 1, 2, 4 mm)."""
    checkpoint_every: int = 200
    """Steps between resumable ``last.pt`` checkpoints."""
    log_every: int = 10
    """Steps between ``log.csv`` rows."""
    max_steps: int | None = None
    """Stop after this many steps in total (None: epochs x steps_per_epoch)."""
    init_from: str | None = None
    """Checkpoint (``raymvs train`` run file or exported weights) whose model weights start the
    run instead of a random initialisation: a second training phase. The schedule, optimizer
    and step count start afresh."""
    freeze: tuple[str, ...] = ()
    """Parts kept fixed: ``"features"`` (2D U-Net), ``"coarse"`` (cost volume + 3D U-Net),
    ``"ray"`` (epipolar transformer + ray field: with all three only the photo gate learns). The
    paper's authors trained the ray stage on a fixed coarse stage; with both frozen a step
    back-propagates through the ray stage only (which is most of a step's time anyway: with
    both frozen, 2048 rays per sample took 1.7 s per step, the whole network with 1024 1.6 s)."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights (0: off). Validation, ``best.pt``,
    ``epoch_XXX.pt`` and the weights that inference loads are the average; the raw weights
    stay in the checkpoint for resuming. The decay ramps up as min(d, (1 + n) / (10 + n))."""

    def __post_init__(self) -> None:
        bad = sorted(set(self.freeze) - set(FREEZABLE))
        if bad:
            raise ValueError(f"freeze: unknown part(s) {bad}; valid: {list(FREEZABLE)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not isinstance(self.loss, LossWeights):
            raise ValueError(f"loss must be LossWeights, got {type(self.loss).__name__}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A saved config (``config.json``'s ``train``, a TOML ``[train]`` table).

        ``geometry_autocast``, which older run folders and recipes still carry, is dropped: it ran
        the plane sweep and the ray points in bf16 (the shipped phase 1); the geometry now always
        runs in float32."""
        data = dict(data)
        if data.pop("geometry_autocast", False):
            logger.warning(
                "training option geometry_autocast = true ignored: the plane sweep and the ray "
                "points now always run in float32"
            )
        return super().from_dict(data)
