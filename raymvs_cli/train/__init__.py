"""Training RayMVSNet.

- config.py: ``TrainConfig`` (a ``core.settings.Settings`` dataclass), ``FREEZABLE``.
- dataset.py: ``MVSDataset`` (DTU / MVSNet layouts) and ``build_datasets`` (train / val split).
- rays.py: which rays the ray stage is trained and validated on.
- trainer.py: ``Trainer`` (steps, validation, checkpoints, resume) and the ``learning_rate``
  schedule; runlog.py and plots.py: the run folder's logs and ``loss_curve.png``.
- surgery.py: growing a model from a smaller one's weights, and pruning unused channels.
- pseudo_labels.py: a reconstruction's filtered depth maps as training labels (self-training).
"""

from .config import FREEZABLE, TrainConfig
from .dataset import MVSDataset, build_datasets
from .plots import plot_loss_curve
from .rays import select_rays
from .trainer import Trainer, learning_rate

__all__ = [
    "FREEZABLE",
    "MVSDataset",
    "Trainer",
    "TrainConfig",
    "build_datasets",
    "learning_rate",
    "plot_loss_curve",
    "select_rays",
]
