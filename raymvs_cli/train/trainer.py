"""The RayMVSNet trainer: schedule, steps, validation, checkpoints, resume.

Steps per iteration:
1. Features + coarse stage on the whole crop (the coarse loss sees every pixel).
2. Pick ``rays_per_sample`` reference rays with GT, biased towards depth edges and towards pixels
   whose coarse depth is off by more than 2 intervals (where the ray stage matters most; rays.py).
3. Ray stage on those rays only, with Gaussian noise on the coarse depth (paper section 4.4).
4. Multi-task loss (models/losses.py), Adam, learning rate x ``lr_decay`` every ``lr_decay_every``
   epochs (paper: 5e-4, x0.9 every 2 epochs).

Run folder: ``last.pt`` (resumable, written every ``checkpoint_every`` steps, at each epoch end
and on Ctrl-C), ``epoch_XXX.pt``, ``best.pt`` (best validation final-depth MAE in intervals),
``log.csv`` (per logged step), ``val.jsonl`` (per epoch; both written by runlog.py),
``loss_curve.png`` (plots.py), ``config.json``.

The configuration is ``TrainConfig`` (config.py); the datasets come from ``build_datasets``
(dataset.py).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core.errors import RaymvsError
from ..evaluation.metrics import depth_metrics, merge_depth_metrics
from ..io.atomic import atomic_save_torch, atomic_write_text
from ..models.config import ModelConfig
from ..models.cost_volume import sample_map
from ..models.losses import raymvsnet_loss
from ..models.raymvsnet import RayMVSNet, RayViews
from ..weights import read_weights_file, resolve_device
from .config import FREEZABLE, TrainConfig
from .dataset import MVSDataset
from .plots import plot_loss_curve
from .rays import pixel_rays, ray_pixels, select_rays, teacher_centers, validation_rays
from .runlog import append_csv, append_jsonl, truncate_logs
from .surgery import first_transformer_layers, lighter_coarse_stage, load_grown

logger = logging.getLogger(__name__)


def learning_rate(cfg: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """Step-wise schedule: warm-up, then x lr_decay every lr_decay_every epochs."""
    epoch = step // steps_per_epoch
    lr = cfg.lr * cfg.lr_decay ** (epoch // cfg.lr_decay_every)
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        lr *= (step + 1) / cfg.warmup_steps
    return lr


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
        if cfg.init_from:
            init = read_weights_file(Path(cfg.init_from))
            try:
                was = init["model_config"]
                new = []  # parts this model has beyond the initial weights
                if model_cfg.photo_search and not was.get("photo_search"):
                    new.append("photo_gate.")  # a new, learned gate
                if model_cfg.unet3d_levels > was.get("unet3d_levels", 2):
                    new.append("unet3d.level3.")  # a deeper 3D U-Net level, zero at first
                # NCC channels beyond the initial weights' are new inputs, weighted zero at first
                ncc_from = len(was.get("ncc_scales", (1,))) if was.get("use_ncc_feature") else 0
                state = init["model"]
                was_layers = was.get("transformer_layers", ModelConfig.transformer_layers)
                if model_cfg.transformer_layers < was_layers:
                    # a shallower ray stage starts from the first layers of the deeper one
                    state = first_transformer_layers(state, model_cfg.transformer_layers)
                was_volume = was.get("volume_feature_channels", ModelConfig.volume_feature_channels)
                was_kernel = was.get("unet3d_head_kernel", 3)
                if (model_cfg.volume_feature_channels, model_cfg.unet3d_head_kernel) != (
                    was_volume,
                    was_kernel,
                ):
                    # a cheaper coarse stage starts from a subset of the trained one
                    state = lighter_coarse_stage(
                        state, model_cfg.volume_feature_channels, model_cfg.unet3d_head_kernel
                    )
                load_grown(self.model, state, tuple(new), ncc_from)
            except (RuntimeError, ValueError) as exc:
                first = str(exc).splitlines()[0]
                raise RaymvsError(
                    f"{cfg.init_from}: weights do not match the model config ({first})"
                ) from None
        parts = [getattr(self.model, name) for part in cfg.freeze for name in FREEZABLE[part]]
        self.frozen = [module for module in parts if module is not None]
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
            with torch.set_grad_enabled(
                torch.is_grad_enabled() and not {"features", "coarse"} <= frozen
            ):
                coarse = m.coarse_stage(feats["quarter"], K, T, dmin, dmax)
        gt = batch["depth"]
        B, H, W = gt.shape
        interval = (dmax - dmin) / (self.model_cfg.num_depth - 1)
        with torch.no_grad():
            uv_all = pixel_rays(B, H, W, dev)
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
                idx = validation_rays(B, H, W, rays, dev)
        uv = ray_pixels(idx, W)
        gt_rays = gt.reshape(B, -1).gather(1, idx)
        center = None
        if train and cfg.teacher_fraction > 0:
            center = teacher_centers(
                gt_rays, dmin, dmax, self.model_cfg, cfg.teacher_fraction, self.generator
            )
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
            views = RayViews.of_features(feats, K, T, dmin, dmax)
            out = m.ray_stage(views, coarse, uv, cfg.coarse_noise if train else 0.0, center)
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
        if "depth_field" in out:
            field = out["depth_field"].detach()
            res["err_field_int"] = float(((field - gt_rays).abs() / iv)[valid].mean())
            res["gate_mean"] = float(out["photo_gate"].detach()[valid].mean())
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
        keys = [("coarse", "coarse_depth"), ("final", "depth"), ("sdf", "depth_sdf")]
        if self.model_cfg.photo_search:  # the ray field's own depth, before the photo gate
            keys.append(("field", "depth_field"))
        per: dict[str, list[dict[str, float]]] = {name: [] for name, _ in keys}
        for i in idx:
            item = self.val_set[int(i)]
            batch = _to({k: v[None] for k, v in item.items()}, self.device)
            out, gt_rays, _, interval = self._forward(batch, False, self.cfg.val_rays)
            for name, key in keys:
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
        truncate_logs(self.run_dir, self.step)  # rows of an interrupted run past the checkpoint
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
                        append_csv(log_path, res)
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
        append_jsonl(self.run_dir / "val.jsonl", record)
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
