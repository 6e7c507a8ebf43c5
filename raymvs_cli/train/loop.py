"""The RayMVSNet training loop: schedule, ray sampling, validation, checkpoints, resume.

Steps per iteration:
1. Features + coarse stage on the whole crop (the coarse loss sees every pixel).
2. Pick ``rays_per_sample`` reference rays with GT, biased towards depth edges and towards pixels
   whose coarse depth is off by more than 2 intervals (where the ray stage matters most).
3. Ray stage on those rays only, with Gaussian noise on the coarse depth (paper section 4.4).
4. Multi-task loss (models/losses.py), Adam, learning rate x ``lr_decay`` every ``lr_decay_every``
   epochs (paper: 5e-4, x0.9 every 2 epochs).

Run folder: ``last.pt`` (resumable, written every ``checkpoint_every`` steps, at each epoch end
and on Ctrl-C), ``epoch_XXX.pt``, ``best.pt`` (best validation final-depth MAE in intervals),
``log.csv``
(per logged step), ``val.jsonl`` (per epoch), ``loss_curve.png``, ``config.json``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import RaymvsError
from ..io.atomic import atomic_save_torch, atomic_write_text
from ..metrics import depth_metrics, merge_depth_metrics
from ..models.config import ModelConfig
from ..models.cost_volume import hypothesis_interval
from ..models.losses import LossWeights, raymvsnet_loss
from ..models.raymvsnet import RayMVSNet, sample_map
from ..weights import read_weights_file, resolve_device
from .dataset import MVSDataset

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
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
    """"bf16" autocast (fp32 master weights) or "fp32"."""
    geometry_autocast: bool = False
    """With bf16: also run the plane sweep, the cost-volume variance and the ray points'
    projections in bf16 (see ``RayMVSNet.geometry_autocast``; their precision is then ~0.4 %,
    1-2 px). Only to reproduce the runs made before float32 geometry (the shipped phase 1)."""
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
    """Parts kept fixed: ``"features"`` (2D U-Net), ``"coarse"`` (cost volume + 3D U-Net). The
    paper's authors trained the ray stage on a fixed coarse stage; with both frozen a step
    back-propagates through the ray stage only (which is most of a step's time anyway: with
    both frozen, 2048 rays per sample took 1.7 s per step, the whole network with 1024 1.6 s)."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights (0: off). Validation, ``best.pt``,
    ``epoch_XXX.pt`` and the weights that inference loads are the average; the raw weights
    stay in the checkpoint for resuming. The decay ramps up as min(d, (1 + n) / (10 + n))."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["crop"] = list(self.crop)
        d["val_crop"] = None if self.val_crop is None else list(self.val_crop)
        d["val_abs_thresholds"] = list(self.val_abs_thresholds)
        d["freeze"] = list(self.freeze)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        valid = {f.name for f in fields(cls)}
        unknown = set(data) - valid
        if unknown:
            raise ValueError(
                f"unknown training option(s) {sorted(unknown)}; valid: {sorted(valid)}"
            )
        data = dict(data)
        if "crop" in data:
            data["crop"] = tuple(data["crop"])
        if data.get("val_crop") is not None:
            data["val_crop"] = tuple(data["val_crop"])
        if "val_abs_thresholds" in data:
            data["val_abs_thresholds"] = tuple(data["val_abs_thresholds"])
        if "freeze" in data:
            data["freeze"] = tuple(data["freeze"])
            bad = set(data["freeze"]) - set(FREEZABLE)
            if bad:
                raise ValueError(f"freeze: unknown part(s) {sorted(bad)}; valid: {list(FREEZABLE)}")
        if isinstance(data.get("loss"), dict):
            data["loss"] = LossWeights(**data["loss"])
        return cls(**data)


FREEZABLE: dict[str, tuple[str, ...]] = {
    "features": ("feature_net",),
    "coarse": ("cost_volume", "unet3d"),
}
"""Parts of RayMVSNet that ``TrainConfig.freeze`` can keep fixed -> their submodules."""


def learning_rate(cfg: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """Step-wise schedule: warm-up, then x lr_decay every lr_decay_every epochs."""
    epoch = step // steps_per_epoch
    lr = cfg.lr * cfg.lr_decay ** (epoch // cfg.lr_decay_every)
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        lr *= (step + 1) / cfg.warmup_steps
    return lr


def select_rays(
    gt: torch.Tensor,
    edges: torch.Tensor,
    coarse_full: torch.Tensor | None,
    interval: torch.Tensor,
    count: int,
    generator: torch.Generator,
    edge_weight: float = 4.0,
    hard_weight: float = 4.0,
) -> torch.Tensor:
    """Pick ``count`` flat pixel indices per sample among pixels with GT, biased to depth edges
    and to pixels whose coarse depth is more than 2 intervals off.

    Args: gt, edges (B, H, W); coarse_full (B, H, W) or None; interval (B,). Returns (B, count).
    """
    B = gt.shape[0]
    valid = (gt > 0).reshape(B, -1).float()
    w = 1.0 + edge_weight * edges.reshape(B, -1).float()
    if coarse_full is not None:
        hard = (coarse_full - gt).abs() > 2 * interval.reshape(B, 1, 1)
        w = w + hard_weight * hard.reshape(B, -1).float()
    w = w * valid
    # samples without any GT: uniform (their rays are masked in the loss anyway)
    empty = w.sum(1) <= 0
    w[empty] = 1.0
    n = w.shape[1]
    replace_ = count > int(valid.sum(1).min().item())
    return torch.multinomial(
        w, min(count, n) if not replace_ else count, replace_, generator=generator
    )


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class Trainer:
    """Owns model, optimizer, data and run folder. See the module docstring."""

    def __init__(
        self,
        run_dir: Path,
        train_set: MVSDataset,
        val_set: MVSDataset | None,
        cfg: TrainConfig,
        model_cfg: ModelConfig,
        meta: dict[str, Any] | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.cfg = cfg
        self.model_cfg = model_cfg
        self.meta = dict(meta or {})
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.model = RayMVSNet(model_cfg).to(self.device)
        self.model.geometry_autocast = cfg.geometry_autocast
        if cfg.init_from:
            init = read_weights_file(Path(cfg.init_from))
            try:
                self.model.load_state_dict(init["model"], strict=True)
            except RuntimeError as exc:
                first = str(exc).splitlines()[0]
                raise RaymvsError(
                    f"{cfg.init_from}: weights do not match the model config ({first})"
                ) from None
        self.frozen = [getattr(self.model, name) for part in cfg.freeze for name in FREEZABLE[part]]
        for module in self.frozen:
            module.requires_grad_(False)
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(trainable, lr=cfg.lr)
        self.ema: dict[str, torch.Tensor] | None = None
        if cfg.ema_decay > 0:
            self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.train_set = train_set
        self.val_set = val_set
        self.steps_per_epoch = cfg.steps_per_epoch or max(1, len(train_set) // cfg.batch_size)
        self.total_steps = cfg.epochs * self.steps_per_epoch
        if cfg.max_steps is not None:
            self.total_steps = min(self.total_steps, cfg.max_steps)
        self.step = 0
        self.best = math.inf
        self.history: list[dict[str, Any]] = []
        self.generator = torch.Generator().manual_seed(cfg.seed + 1)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        extra = {} if self.ema is None else {"train_model": self.model.state_dict()}
        return {
            # what inference loads: the weight average when there is one
            "model": self.model.state_dict() if self.ema is None else self.ema,
            **extra,
            "model_config": self.model_cfg.to_dict(),
            "train_config": self.cfg.to_dict(),
            "optimizer": self.opt.state_dict(),
            "step": self.step,
            "best": self.best,
            "history": self.history,
            "torch_rng": torch.get_rng_state(),
            "ray_rng": self.generator.get_state(),
            "meta": self.meta,
        }

    def save(self, name: str) -> Path:
        path = self.run_dir / name
        atomic_save_torch(path, self.state())
        return path

    def load(self, path: Path) -> None:
        data = torch.load(path, map_location="cpu", weights_only=True)
        self.model.load_state_dict(data.get("train_model", data["model"]), strict=True)
        if self.ema is not None:
            self.ema = {k: v.to(self.device) for k, v in data["model"].items()}
        self.opt.load_state_dict(data["optimizer"])
        self.step = int(data["step"])
        self.best = float(data["best"])
        self.history = list(data.get("history", []))
        torch.set_rng_state(data["torch_rng"])
        self.generator.set_state(data["ray_rng"])

    # ------------------------------------------------------------------ one step
    def _forward(self, batch: dict[str, torch.Tensor], train: bool, rays: int):
        cfg = self.cfg
        m = self.model
        dev = self.device
        use_bf16 = cfg.precision == "bf16"
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
            images, K, T = batch["images"], batch["K"], batch["cam_from_world"]
            dmin, dmax = batch["depth_min"], batch["depth_max"]
            frozen = set(cfg.freeze)
            with torch.set_grad_enabled(torch.is_grad_enabled() and "features" not in frozen):
                feats = m.extract_features(images)
            with torch.set_grad_enabled(torch.is_grad_enabled() and frozen != set(FREEZABLE)):
                coarse = m.coarse_stage(feats["quarter"], K, T, dmin, dmax)
        gt = batch["depth"]
        B, H, W = gt.shape
        interval = (dmax - dmin) / (self.model_cfg.num_depth - 1)
        with torch.no_grad():
            uv_all = (
                torch.stack(
                    torch.meshgrid(
                        torch.arange(W, device=dev, dtype=torch.float32),
                        torch.arange(H, device=dev, dtype=torch.float32),
                        indexing="xy",
                    ),
                    -1,
                )
                .reshape(1, -1, 2)
                .expand(B, -1, -1)
            )
            coarse_full = sample_map(coarse["depth"].detach().float()[:, None], uv_all)
            coarse_full = coarse_full.reshape(B, H, W)
            if train:
                idx = select_rays(
                    gt,
                    batch["edges"],
                    coarse_full,
                    interval,
                    rays,
                    self.generator,
                    cfg.edge_weight,
                    cfg.hard_weight,
                )
            else:
                g = torch.Generator().manual_seed(12345)
                idx = torch.stack([torch.randperm(H * W, generator=g)[:rays] for _ in range(B)]).to(
                    dev
                )
        uv = torch.stack([idx % W, idx // W], -1).float()
        gt_rays = gt.reshape(B, -1).gather(1, idx)
        center = None
        if train and cfg.teacher_fraction > 0:
            iv = hypothesis_interval(
                gt_rays.clamp(min=1e-6),
                dmin,
                dmax,
                self.model_cfg.num_depth,
                self.model_cfg.depth_spacing,
            )
            half = self.model_cfg.sample_half_range * iv
            offset = (torch.rand(gt_rays.shape, generator=self.generator) * 2 - 1).to(dev)
            center = gt_rays + 0.9 * half * offset
            pick = torch.rand(gt_rays.shape, generator=self.generator).to(dev)
            pick = (pick < cfg.teacher_fraction) & (gt_rays > 0)
            center = torch.where(pick, center, torch.full_like(center, math.nan))
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
            out = m.ray_stage(
                feats["full"],
                K,
                T,
                coarse,
                dmin,
                dmax,
                uv,
                cfg.coarse_noise if train else 0.0,
                center,
            )
        out = {k: v.float() for k, v in out.items()}
        out["coarse_depth_map"] = coarse["depth"].float()
        gt_coarse = gt[:, ::4, ::4]
        out["coarse_depth_map"] = out["coarse_depth_map"][
            :, : gt_coarse.shape[1], : gt_coarse.shape[2]
        ]
        return out, gt_rays, gt_coarse, interval

    def _update_ema(self) -> None:
        if self.ema is None:
            return
        d = min(self.cfg.ema_decay, (1 + self.step) / (10 + self.step))
        with torch.no_grad():
            for k, v in self.model.state_dict().items():
                if v.dtype.is_floating_point:
                    self.ema[k].mul_(d).add_(v.detach(), alpha=1 - d)
                else:
                    self.ema[k].copy_(v)

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        self.model.train()
        for module in self.frozen:
            module.eval()  # fixed batch-norm statistics too
        out, gt_rays, gt_coarse, interval = self._forward(batch, True, self.cfg.rays_per_sample)
        loss_in = dict(out)
        loss_in["coarse_depth"] = out["coarse_depth_map"]
        terms = raymvsnet_loss(loss_in, gt_rays, gt_coarse, interval, self.cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self._update_ema()
        with torch.no_grad():
            valid = gt_rays > 0
            iv = interval.reshape(-1, 1).expand_as(gt_rays)
            err_f = ((out["depth"] - gt_rays).abs() / iv)[valid].mean()
            err_c = ((out["coarse_depth"] - gt_rays).abs() / iv)[valid].mean()
        res = {k: float(v.detach()) for k, v in terms.items()}
        res["err_final_int"] = float(err_f)
        res["err_coarse_int"] = float(err_c)
        return res

    @torch.no_grad()
    def validate(self) -> dict[str, dict[str, float]]:
        """Depth metrics of coarse / final (l) / SDF zero crossing on held-out samples."""
        if self.val_set is None:
            return {}
        if self.ema is not None:  # validate the weight average, then restore the raw weights
            raw = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            self.model.load_state_dict(self.ema)
            try:
                return self._validate()
            finally:
                self.model.load_state_dict(raw)
        return self._validate()

    def _validate(self) -> dict[str, dict[str, float]]:
        self.model.eval()
        n = min(self.cfg.val_samples, len(self.val_set))
        idx = np.linspace(0, len(self.val_set) - 1, n).round().astype(int)
        per: dict[str, list[dict[str, float]]] = {"coarse": [], "final": [], "sdf": []}
        for i in idx:
            item = self.val_set[int(i)]
            batch = _to({k: v[None] for k, v in item.items()}, self.device)
            out, gt_rays, _, interval = self._forward(batch, False, self.cfg.val_rays)
            for name, key in (("coarse", "coarse_depth"), ("final", "depth"), ("sdf", "depth_sdf")):
                m = depth_metrics(
                    out[key], gt_rays, interval=interval, abs_thresholds=self.cfg.val_abs_thresholds
                )
                m["mae_int"] = m["mae"] / float(interval)
                per[name].append(m)
        merged = {k: merge_depth_metrics(v) for k, v in per.items()}
        for k, v in per.items():  # mean error in intervals, per sample averaged
            merged[k]["mae_int"] = float(np.mean([x["mae_int"] for x in v]))
        return merged

    # ------------------------------------------------------------------ the loop
    def fit(self, on_step: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            self.run_dir / "config.json",
            json.dumps(
                {"train": cfg.to_dict(), "model": self.model_cfg.to_dict(), "meta": self.meta},
                indent=2,
            ),
        )
        log_path = self.run_dir / "log.csv"
        _truncate_logs(self.run_dir, self.step)  # rows of an interrupted run past the checkpoint
        t_start = time.time()
        step_at_start = self.step
        try:
            while self.step < self.total_steps:
                epoch = self.step // self.steps_per_epoch
                self.train_set.epoch_seed = cfg.seed * 1000 + epoch
                perm = torch.randperm(
                    len(self.train_set),
                    generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch),
                ).tolist()
                need = self.steps_per_epoch * cfg.batch_size
                order = (perm * (need // len(perm) + 1))[:need]
                skip = (self.step - epoch * self.steps_per_epoch) * cfg.batch_size
                loader = torch.utils.data.DataLoader(
                    self.train_set,
                    batch_size=cfg.batch_size,
                    sampler=order[skip:],
                    num_workers=cfg.workers,
                    drop_last=True,
                    persistent_workers=False,
                )
                for batch in loader:
                    if self.step >= self.total_steps:
                        break
                    lr = learning_rate(cfg, self.step, self.steps_per_epoch)
                    for g in self.opt.param_groups:
                        g["lr"] = lr
                    t0 = time.time()
                    res = self.train_step(_to(batch, self.device))
                    self.step += 1
                    res.update(step=self.step, epoch=epoch, lr=lr, seconds=time.time() - t0)
                    if self.step % cfg.log_every == 0 or self.step == 1:
                        _append_csv(log_path, res)
                    if on_step is not None:
                        elapsed = time.time() - t_start
                        rate = (self.step - step_at_start) / max(elapsed, 1e-6)
                        on_step({**res, "total_steps": self.total_steps, "it_s": rate})
                    if self.step % cfg.checkpoint_every == 0:
                        self.save("last.pt")
                    if self.step % self.steps_per_epoch == 0 or self.step == self.total_steps:
                        self._end_epoch(epoch)
        except KeyboardInterrupt:
            self.save("last.pt")
            logger.warning(
                "interrupted at step %d; resume with --resume %s", self.step, self.run_dir
            )
            raise
        self.save("last.pt")
        return {"steps": self.step, "best": self.best, "history": self.history}

    def _end_epoch(self, epoch: int) -> None:
        val = self.validate()
        record = {"epoch": epoch, "step": self.step, "val": val}
        self.history.append(record)
        with open(self.run_dir / "val.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")
        score = val.get("final", {}).get("mae_int", math.nan) if val else -self.step
        self.save(f"epoch_{epoch:03d}.pt")
        if score == score and score < self.best:  # not NaN
            self.best = score
            self.save("best.pt")
        self.save("last.pt")
        try:
            plot_loss_curve(self.run_dir)
        except Exception as exc:  # noqa: BLE001 - a plot must never stop training
            logger.warning("loss curve not written: %s", exc)
        if val:
            logger.info(
                "epoch %d: val MAE (intervals) coarse %.3f final %.3f sdf %.3f",
                epoch,
                val["coarse"]["mae_int"],
                val["final"]["mae_int"],
                val["sdf"]["mae_int"],
            )


def _truncate_logs(run_dir: Path, step: int) -> None:
    """Drop ``log.csv`` / ``val.jsonl`` rows after ``step``: a run interrupted after its last
    checkpoint logged steps that the resumed run recomputes (they would appear twice)."""
    log_path = run_dir / "log.csv"
    if log_path.exists():
        with open(log_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        kept = [r for r in rows if int(float(r["step"])) <= step]
        if len(kept) < len(rows):
            with open(log_path, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(kept)
    val_path = run_dir / "val.jsonl"
    if val_path.exists():
        lines = [ln for ln in val_path.read_text().splitlines() if ln.strip()]
        kept_lines = [ln for ln in lines if json.loads(ln)["step"] <= step]
        if len(kept_lines) < len(lines):
            val_path.write_text("".join(ln + "\n" for ln in kept_lines))


def _append_csv(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def plot_loss_curve(run_dir: Path) -> Path:
    """loss_curve.png from log.csv (training terms) and val.jsonl (validation MAE)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.atomic import atomic_write

    rows = list(csv.DictReader(open(run_dir / "log.csv")))
    steps = [int(r["step"]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key in ("total", "position", "sdf", "coarse"):
        if rows and key in rows[0]:
            axes[0].plot(steps, [float(r[key]) for r in rows], label=key, lw=1)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss terms")
    axes[0].legend()
    for key in ("err_coarse_int", "err_final_int"):
        if rows and key in rows[0]:
            axes[1].plot(
                steps, [float(r[key]) for r in rows], lw=0.8, alpha=0.5, label=f"train {key}"
            )
    val_path = run_dir / "val.jsonl"
    if val_path.exists():
        recs = [json.loads(x) for x in open(val_path) if x.strip()]
        for name in ("coarse", "final", "sdf"):
            pts = [(r["step"], r["val"][name]["mae_int"]) for r in recs if r.get("val")]
            if pts:
                axes[1].plot(*zip(*pts, strict=True), marker="o", label=f"val {name}")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("step")
    axes[1].set_title("depth error (coarse intervals)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    out = run_dir / "loss_curve.png"
    with atomic_write(out) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return out


def build_datasets(
    data_root: Path,
    layout: str,
    cfg: TrainConfig,
    val_root: Path | None = None,
    val_fraction: float = 0.05,
) -> tuple[MVSDataset, MVSDataset | None]:
    """Training and validation sets: DTU scan lists, or held-out synthetic scenes (``val_root``, or
    the last ``val_fraction`` of the scene folders in ``data_root``)."""
    common = dict(views=cfg.views, src_pool=cfg.src_pool)
    tr = dict(common, crop=cfg.crop, downscale_prob=cfg.downscale_prob)
    va = dict(common, crop=cfg.val_crop or cfg.crop)
    probe = MVSDataset(data_root, layout, "train", augment=False, **tr)
    if probe.layout == "dtu":
        train = MVSDataset(data_root, "dtu", "train", augment=True, **tr)
        try:
            val = MVSDataset(data_root, "dtu", "val", augment=False, lights=(3,), **va)
        except RaymvsError:
            logger.warning("%s: no DTU validation scans present; validation skipped", data_root)
            val = None
        return train, val
    if val_root is not None:
        train = MVSDataset(data_root, "mvsnet", augment=True, **tr)
        return train, MVSDataset(val_root, "mvsnet", augment=False, **va)
    names = sorted(
        p.name for p in Path(data_root).iterdir() if p.is_dir() and (p / "cams").is_dir()
    )
    if len(names) < 2:
        return MVSDataset(data_root, "mvsnet", augment=True, **tr), None
    n_val = max(1, int(round(len(names) * val_fraction)))
    train = MVSDataset(data_root, "mvsnet", augment=True, scenes=names[:-n_val], **tr)
    val = MVSDataset(data_root, "mvsnet", augment=False, scenes=names[-n_val:], **va)
    return train, val


def with_overrides(cfg: TrainConfig, **kw: Any) -> TrainConfig:
    kw = {k: v for k, v in kw.items() if v is not None}
    valid = {f.name for f in fields(cfg)}
    unknown = set(kw) - valid
    if unknown:
        raise ValueError(f"unknown training option(s) {sorted(unknown)}; valid: {sorted(valid)}")
    return replace(cfg, **kw)
