"""`raymvs train`: train RayMVSNet on the DTU training layout or on synthetic scenes."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import click

from ..core.console import console, make_progress
from ..core.errors import RaymvsError
from ._config import threads_option

logger = logging.getLogger(__name__)


def parse_crop(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        h, w = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected HxW, e.g. 256x320") from None
    if h <= 0 or w <= 0 or h % 16 or w % 16:
        raise click.BadParameter(f"{value!r}: height and width must be positive multiples of 16")
    return h, w


def read_config_file(path: Path) -> dict[str, Any]:
    """TOML (or YAML if PyYAML is installed) with optional [train] and [model] tables."""
    if not path.is_file():
        raise RaymvsError(f"{path}: config file not found")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore[import-untyped]
            except ImportError:
                raise RaymvsError(f"{path}: YAML configs need PyYAML; use TOML instead") from None
            data = yaml.safe_load(text) or {}
        else:
            import tomllib

            data = tomllib.loads(text)
    except RaymvsError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise RaymvsError(f"{path}: cannot parse config ({exc})") from None
    if not isinstance(data, dict):
        raise RaymvsError(f"{path}: config must be a table of options")
    unknown = set(data) - {"train", "model", "data"}
    if unknown:
        raise RaymvsError(f"{path}: unknown sections {sorted(unknown)} (use train, model, data)")
    return data


@click.command("train")
@click.option(
    "--dataset",
    type=click.Choice(["dtu", "synthetic", "pseudo"]),
    default="synthetic",
    show_default=True,
    help="DTU training layout, scenes from `raymvs synth`, or pseudo: self-training on the "
    "photos of a finished `raymvs reconstruct` (--data-root its OUT_work folder), the depth "
    "its consistency filter kept as the labels (experimental).",
)
@click.option(
    "--data-root", type=click.Path(path_type=Path), help="Dataset folder (pseudo: a work folder)."
)
@click.option(
    "--generate",
    type=int,
    help="Synthetic only: render this many scenes first "
    "(into --data-root, default RUN_DIR/data; resumable).",
)
@click.option(
    "--val-root",
    type=click.Path(path_type=Path),
    help="Held-out synthetic scenes (default: the last 5% of --data-root).",
)
@click.option("--epochs", type=int)
@click.option("--steps-per-epoch", type=int)
@click.option("--batch-size", type=int)
@click.option("--lr", type=float, help="Initial learning rate (default 5e-4, x0.9 every 2 epochs).")
@click.option("--views", type=int, help="Views per sample (default 3).")
@click.option("--crop", help="Training crop HxW (default 256x320).")
@click.option("--rays", "rays_per_sample", type=int, help="Supervised rays per sample.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]))
@threads_option
@click.option("--precision", type=click.Choice(["bf16", "fp32"]))
@click.option("--workers", type=int)
@click.option("--seed", type=int)
@click.option("--max-steps", type=int)
@click.option("--out", "out_dir", type=click.Path(path_type=Path), help="Run folder.")
@click.option(
    "--init-from",
    type=click.Path(path_type=Path),
    help="Start from these weights (a run's checkpoint or exported weights, e.g. the shipped "
    "ones) instead of a random network; its model config is used.",
)
@click.option(
    "--freeze",
    type=click.Choice(["features", "coarse"]),
    multiple=True,
    help="Keep this part fixed (with --init-from): features, coarse. Repeatable.",
)
@click.option("--ema", "ema_decay", type=float, help="Weight moving-average decay (e.g. 0.995).")
@click.option(
    "--resume",
    "resume_dir",
    type=click.Path(path_type=Path),
    help="Continue the run in this folder exactly where it stopped.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path),
    help="TOML/YAML with [train] and [model] tables; flags override it.",
)
@click.option(
    "--model-option",
    "model_options",
    multiple=True,
    metavar="KEY=VALUE",
    help="Model config override, e.g. ray_model=avgpool (ablations).",
)
def command(
    dataset, data_root, generate, val_root, config_file, model_options, resume_dir, out_dir, **flags
) -> None:
    """Train RayMVSNet (progress, checkpoints, validation every epoch, Ctrl-C saves)."""
    from ..models.config import ModelConfig
    from ..train import TrainConfig, Trainer, build_datasets

    flags["crop"] = parse_crop(flags.get("crop"))
    file_cfg = read_config_file(config_file) if config_file else {}
    data_cfg = file_cfg.get("data", {})
    if resume_dir is not None:
        cfg_path = Path(resume_dir) / "config.json"
        if not (Path(resume_dir) / "last.pt").is_file() or not cfg_path.is_file():
            raise RaymvsError(f"{resume_dir}: no resumable run (last.pt / config.json missing)")
        saved = json.loads(cfg_path.read_text())
        try:
            train_cfg = TrainConfig.from_dict(saved["train"])
            model_cfg = ModelConfig.from_dict(saved["model"])
            if flags.get("epochs"):
                train_cfg = train_cfg.with_overrides(epochs=flags["epochs"])
        except ValueError as exc:
            raise RaymvsError(f"{cfg_path}: {exc}") from None
        meta = saved.get("meta", {})
        data_root = Path(meta["data_root"])
        val_root = Path(meta["val_root"]) if meta.get("val_root") else None
        layout = meta.get("layout", "auto")
        out_dir = Path(resume_dir)
    else:
        try:
            train_cfg = TrainConfig.from_dict(file_cfg.get("train", {}))
            init_from = flags.pop("init_from", None)
            flags["freeze"] = tuple(flags.get("freeze") or ()) or None
            if init_from is not None:
                flags["init_from"] = str(Path(init_from).resolve())
            # flags not given on the command line are None: the config file's value stays
            train_cfg = train_cfg.with_overrides(
                **{k: v for k, v in flags.items() if v is not None}
            )
            if train_cfg.freeze and not train_cfg.init_from:
                raise RaymvsError("--freeze needs --init-from (it would freeze random weights)")
            base = ModelConfig()
            if train_cfg.init_from:
                base = _checkpoint_model_config(Path(train_cfg.init_from))
            model_cfg = base.with_overrides(**file_cfg.get("model", {}))
            model_cfg = model_cfg.with_settings(model_options)
        except ValueError as exc:
            raise RaymvsError(str(exc)) from None
        from ..weights import resolve_device

        resolve_device(train_cfg.device)  # no GPU for --device cuda: say so before any work
        out_dir = Path(out_dir or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
        data_root = data_root or (Path(data_cfg["root"]) if "root" in data_cfg else None)
        layout = "dtu" if dataset == "dtu" else "mvsnet"
        if dataset == "synthetic" and generate:
            data_root = data_root or out_dir / "data"
            _generate(data_root, generate, train_cfg.seed)
        if data_root is None:
            raise RaymvsError("--data-root is required (or --generate N for synthetic data)")
        source = None
        if dataset == "pseudo":  # the work folder's kept depths, as an MVSNet scene
            from ..train.pseudo_labels import export_pseudo_labels

            source = str(Path(data_root).resolve())
            data_root = export_pseudo_labels(data_root, out_dir / "pseudo_labels")
        meta = {
            "data_root": str(Path(data_root).resolve()),
            "val_root": str(Path(val_root).resolve()) if val_root else None,
            "layout": layout,
            "dataset": dataset,
            **({"pseudo_labels_from": source} if source else {}),
        }
        if (out_dir / "last.pt").exists():
            raise RaymvsError(f"{out_dir}: already holds a run; use --resume {out_dir} or --out")
    from ..io.lock import folder_lock

    with folder_lock(out_dir, "run folder"):  # one run per folder
        train_set, val_set = build_datasets(Path(data_root), layout, train_cfg, val_root)
        trainer = Trainer(out_dir, train_set, val_set, train_cfg, model_cfg, meta)
        if resume_dir is not None:
            trainer.load(out_dir / "last.pt")
            console.print(f"resuming {out_dir} at step {trainer.step}/{trainer.total_steps}")
        console.print(
            f"training on {len(train_set)} samples ({train_set.layout}), "
            f"{len(val_set) if val_set else 0} validation samples, {trainer.total_steps} steps, "
            f"device {trainer.device}, run folder {out_dir}"
        )
        with make_progress() as progress:
            task = progress.add_task("train", total=trainer.total_steps, completed=trainer.step)

            def on_step(r: dict[str, Any]) -> None:
                progress.update(task, completed=r["step"], description=_step_text(r))

            result = trainer.fit(on_step)
        last = result["history"][-1]["val"] if result["history"] else {}
        if last:
            from ..evaluation.metrics import format_depth_table

            console.print(format_depth_table(last, title="validation (last epoch)"))
        console.print(f"done: {result['steps']} steps; checkpoints in {out_dir}")


def _step_text(r: dict[str, Any]) -> str:
    """The progress line of one logged training step."""
    return (
        f"ep {r['epoch']} loss {r['total']:.3f} (l {r['position']:.3f} s {r['sdf']:.2f}"
        f" c {r['coarse']:.2f}) err {r['err_coarse_int']:.2f}->{r['err_final_int']:.2f}"
        f" int  {r['it_s']:.2f} it/s"
    )


def _checkpoint_model_config(path: Path):
    """The model config stored with a checkpoint (clear error if unreadable)."""
    from ..weights import load_weights

    model, _ = load_weights(path)  # raises RaymvsError for a missing / corrupt file
    return model.config


def _generate(root: Path, n: int, seed: int) -> None:
    from ..synthetic.dataset import generate_dataset
    from ..synthetic.generate import SynthConfig

    with make_progress() as progress:
        task = progress.add_task("render scenes", total=n)
        generate_dataset(
            root,
            n,
            seed,
            SynthConfig(views=10, layout="random"),
            progress=lambda _name, done, total: progress.update(task, completed=done),
        )
