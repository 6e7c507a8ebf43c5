"""Reproduce raymvs's shipped default weights from nothing, in one command.

    .venv/bin/python weights_recipe/recipe.py [--work DIR] [--export PATH]

Steps (each resumable: rendered scenes and the training run are reused when already on disk):
1. Render the synthetic training set and the held-out validation set (fixed seeds, recipe.toml).
2. Train RayMVSNet with the fixed config (``raymvs_cli.train``), validating every epoch.
3. Evaluate the best checkpoint on the held-out scenes at full 640x512 with 5 views: coarse vs
   final ray-field depth.
4. Export the weights with their metadata to ``raymvs_cli/weights/raymvsnet_default.pt`` and write
   ``weights_recipe/results.json`` and ``weights_recipe/loss_curve.png``.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np
import tomllib
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from raymvs_cli.evaluation.metrics import depth_metrics, format_depth_table, merge_depth_metrics  # noqa: E402
from raymvs_cli.io.images import read_image  # noqa: E402
from raymvs_cli.io.pfm import read_pfm  # noqa: E402
from raymvs_cli.io.scene import load_mvsnet_scene  # noqa: E402
from raymvs_cli.models.config import ModelConfig  # noqa: E402
from raymvs_cli.mvs.inference import predict_depth  # noqa: E402
from raymvs_cli.train import TrainConfig, Trainer, build_datasets  # noqa: E402
from raymvs_cli.weights import DEFAULT_WEIGHTS, export_weights, load_weights  # noqa: E402

log = logging.getLogger("recipe")


def render(root: Path, n: int, views: int, seed: int, width: int, height: int, **kw) -> None:
    from raymvs_cli.synthetic.dataset import generate_dataset
    from raymvs_cli.synthetic.generate import SynthConfig

    cfg = SynthConfig(views=views, width=width, height=height, **kw)
    t = time.time()
    generate_dataset(
        root,
        n,
        seed,
        cfg,
        workers=2,
        progress=lambda task, d, tot: log.info("rendered %d/%d scenes into %s", d, tot, root),
    )
    log.info("rendering %s took %.1f s", root, time.time() - t)


def final_evaluation(weights: Path, val_root: Path, views: int, max_refs: int) -> dict:
    """Full-image depth on held-out scenes: coarse vs final (l) vs SDF zero crossing."""
    model, _ = load_weights(weights)
    per: dict[str, list] = {"coarse": [], "final": [], "sdf": []}
    seconds = []
    scenes = sorted(p for p in val_root.iterdir() if (p / "cams").is_dir())
    refs = [(s, r) for s in scenes for r in (0, 5)][:max_refs]
    for scene_dir, ref in refs:
        scene = load_mvsnet_scene(scene_dir)
        src = [i for i, _ in scene.pairs[ref][: views - 1]]
        ids = [ref, *src]
        imgs = np.stack([read_image(scene.views[i].image_path) for i in ids])
        K = np.stack([scene.views[i].K for i in ids])
        T = np.stack([scene.views[i].cam_from_world for i in ids])
        v = scene.views[ref]
        t = time.time()
        out = predict_depth(model, imgs, K, T, v.depth_min, v.depth_max)
        seconds.append(time.time() - t)
        gt = read_pfm(scene.gt_depth_paths[ref])
        interval = (v.depth_max - v.depth_min) / (model.config.num_depth - 1)
        for name, key in (("coarse", "coarse_depth"), ("final", "depth"), ("sdf", "depth_sdf")):
            per[name].append(depth_metrics(out[key], gt, interval=interval))
        log.info(
            "eval %s view %d: coarse MAE %.3f final MAE %.3f (%.1f s)",
            scene_dir.name,
            ref,
            per["coarse"][-1]["mae"],
            per["final"][-1]["mae"],
            seconds[-1],
        )
    res = {k: merge_depth_metrics(v) for k, v in per.items()}
    res["seconds_per_view"] = float(np.median(seconds))
    res["evaluated"] = [f"{s.name}:{r}" for s, r in refs]
    return res


def accumulate_timings(work: Path, this_run: dict[str, float]) -> dict[str, float]:
    """Wall seconds per stage summed over every invocation on this work directory (a resumed
    run's own times alone would hide the time spent before the interruption)."""
    path = work / "timings.json"
    total = json.loads(path.read_text()) if path.exists() else {}
    runs = total.pop("invocations", [])
    runs.append({k: round(v, 1) for k, v in this_run.items()})
    for k, v in this_run.items():
        total[k] = total.get(k, 0.0) + v
    total["total"] = sum(total.get(k, 0.0) for k in this_run)
    path.write_text(json.dumps({**total, "invocations": runs}, indent=2))
    return {k: v for k, v in total.items() if k != "invocations"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", type=Path, default=HERE.parent / "runs" / "recipe")
    ap.add_argument("--export", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--config", type=Path, default=HERE / "recipe.toml")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    conf = tomllib.loads(args.config.read_text())
    d = conf["data"]
    work: Path = args.work
    t0 = time.time()

    train_root, val_root = work / "train_data", work / "val_data"
    render(
        train_root,
        d["train_scenes"],
        d["train_views"],
        d["train_seed"],
        d["width"],
        d["height"],
        layout="random",
        texture_split="train",
        gt_points=False,
        hfov_range=tuple(d.get("hfov_range", (35.0, 65.0))),
        roll_prob=float(d.get("roll_prob", 0.0)),
    )
    render(
        val_root,
        d["val_scenes"],
        d["val_views"],
        d["val_seed"],
        d["width"],
        d["height"],
        layout="dtu",
        texture_split="test",
        scale_range=(1.0, 1.0),
        gt_points=False,
    )
    t_data = time.time() - t0

    cfg = TrainConfig.from_dict(conf["train"])
    model_cfg = ModelConfig.from_dict(conf.get("model", {}))
    run = work / "run"
    meta = {
        "data_root": str(train_root),
        "val_root": str(val_root),
        "layout": "mvsnet",
        "dataset": "synthetic",
    }
    t1 = time.time()

    def on_step(r: dict) -> None:
        if r["step"] % 25 == 0:
            log.info(
                "step %d/%d loss %.4f err coarse %.3f final %.3f int (%.2f it/s)",
                r["step"],
                r["total_steps"],
                r["total"],
                r["err_coarse_int"],
                r["err_final_int"],
                r["it_s"],
            )

    def stop(signum, frame):  # `kill` behaves like Ctrl-C: last.pt is saved, time is counted
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    # phase 1: [train] from a random network; phase 2 (optional [phase2] table: the [train]
    # options it overrides): from phase 1's best checkpoint, in its own run folder
    phases = [(run, cfg)]
    if "phase2" in conf:
        cfg2 = TrainConfig.from_dict(
            {**conf["train"], **conf["phase2"], "init_from": str(run / "best.pt")}
        )
        phases.append((work / "run_phase2", cfg2))
    history: list = []
    steps = 0
    for run_dir, phase_cfg in phases:
        train_set, val_set = build_datasets(train_root, "mvsnet", phase_cfg, val_root)
        trainer = Trainer(run_dir, train_set, val_set, phase_cfg, model_cfg, meta)
        if (run_dir / "last.pt").exists():
            trainer.load(run_dir / "last.pt")
            log.info("%s: resuming training at step %d", run_dir.name, trainer.step)
        try:
            result = trainer.fit(on_step)
        except KeyboardInterrupt:
            accumulate_timings(work, {"data": t_data, "train": time.time() - t1, "final_eval": 0.0})
            log.info("interrupted at step %d; rerun the same command to resume", trainer.step)
            raise SystemExit(130) from None
        history += [{**h, "phase": run_dir.name} for h in result["history"]]
        steps += result["steps"]
        run = run_dir
    t_train = time.time() - t1

    best = run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"
    best_step = int(torch.load(best, map_location="cpu", weights_only=False)["step"])
    fe = conf["final_eval"]
    t2 = time.time()
    final = final_evaluation(best, val_root, fe["views"], fe["max_ref_views"])
    t_eval = time.time() - t2
    from rich.console import Console

    Console().print(
        format_depth_table(
            {k: final[k] for k in ("coarse", "final", "sdf")},
            title="held-out synthetic scenes, 640x512, 5 views",
        )
    )
    model, _ = load_weights(best)
    meta_out = {
        "recipe": "python weights_recipe/recipe.py",
        "recipe_config": conf,
        "train_seed": d["train_seed"],
        "val_seed": d["val_seed"],
        "steps": steps,
        "exported_step": best_step,
        "final_eval": final,
        "val_history": history,
        "machine": f"{platform.machine()} {platform.processor()} {torch.get_num_threads()} threads",
        "torch": str(torch.__version__),
        "timings_s": accumulate_timings(
            work, {"data": t_data, "train": t_train, "final_eval": t_eval}
        ),
    }
    export_weights(args.export, model, meta_out)
    (HERE / "results.json").write_text(json.dumps(meta_out, indent=2, default=float))
    if (run / "loss_curve.png").exists():
        shutil.copy(run / "loss_curve.png", HERE / "loss_curve.png")
    log.info(
        "exported %s (%.1f MB); total %.1f min",
        args.export,
        args.export.stat().st_size / 1e6,
        (time.time() - t0) / 60,
    )


if __name__ == "__main__":
    main()
