"""The network campaign: resumable training stages on top of the recipe's weights.

    .venv/bin/python weights_recipe/campaign.py STAGE [--work DIR] [--max-minutes M]

Each stage (``campaign.toml``) renders the recipe's training and validation scenes if they are not
on disk yet (``recipe.toml`` [data], the same seeds: the benchmark scenes stay unseen), then trains
from the recipe's weights (``RECIPE_EXPORT``) or an earlier stage's ``best.pt`` in ``WORK/STAGE/``
(with ``init_drop_ncc_scales``: without the NCC channels that stage left unused, as
``export_campaign.py --drop-ncc-scales`` ships it).
A stage resumes from its ``last.pt``: stop it at any time (Ctrl-C, SIGTERM, or ``--max-minutes``)
and run the same command again. ``--max-minutes`` ends a sitting cleanly (checkpoint written) so
that a stage can be stopped and resumed; the CPU time of every run is added up in
``WORK/STAGE/timings.json``. The checkpoint and log to keep between runs are copied to
``weights_recipe/campaign/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

import tomllib
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from recipe import render  # noqa: E402

from raymvs_cli.core.signals import Interrupted, handle_stop_signals  # noqa: E402
from raymvs_cli.io.atomic import atomic_save_torch  # noqa: E402
from raymvs_cli.models.config import ModelConfig  # noqa: E402
from raymvs_cli.models.raymvsnet import RayMVSNet  # noqa: E402
from raymvs_cli.train import TrainConfig, Trainer, build_datasets  # noqa: E402
from raymvs_cli.train.surgery import without_ncc_scales  # noqa: E402

log = logging.getLogger("campaign")
RECIPE_EXPORT = HERE / "campaign" / "recipe_export.pt"
"""The recipe's weights (``recipe.py``, phases 1-2), where stage 1
starts: kept here so that the campaign does not depend on what ships now."""


def training_kw(d: dict) -> dict:
    """Size and generator settings of the recipe's training scenes (``recipe.toml`` [data])."""
    return dict(
        width=d["width"], height=d["height"], layout="random", texture_split="train",
        gt_points=False, hfov_range=tuple(d.get("hfov_range", (35.0, 65.0))),
        roll_prob=float(d.get("roll_prob", 0)),
    )  # fmt: skip


def render_data(work: Path) -> tuple[Path, Path]:
    d = tomllib.loads((HERE / "recipe.toml").read_text())["data"]
    train_root, val_root = work / "train_data", work / "val_data"
    render(train_root, d["train_scenes"], d["train_views"], d["train_seed"], **training_kw(d))
    render(
        val_root, d["val_scenes"], d["val_views"], d["val_seed"], d["width"], d["height"],
        layout="dtu", texture_split="test", scale_range=(1.0, 1.0), gt_points=False,
    )  # fmt: skip
    return train_root, val_root


def extra_training_data(work: Path, stage: str, base: Path, extra: list[dict]) -> Path:
    """The recipe's training scenes plus a stage's extra ones (``[STAGE.data] extra``, each a
    table of ``scenes``, ``seed`` and generator settings such as ``low_texture``), rendered into
    ``WORK/train_data_SEED/`` and gathered by symbolic links in ``WORK/train_data_STAGE/``."""
    d = tomllib.loads((HERE / "recipe.toml").read_text())["data"]
    sets = [("a", base)]
    for k, e in enumerate(extra):
        e = dict(e)
        n, seed = int(e.pop("scenes")), int(e.pop("seed"))
        if seed in (d["train_seed"], d["val_seed"]):
            raise SystemExit(f"{stage}: extra data seed {seed} is the recipe's own")
        root = work / f"train_data_{seed}"
        render(root, n, d["train_views"], seed, **{**training_kw(d), **e})
        sets.append((chr(ord("b") + k), root))
    joined = work / f"train_data_{stage}"
    if joined.exists():
        shutil.rmtree(joined)
    joined.mkdir(parents=True)
    for prefix, root in sets:
        for scene in sorted(p for p in root.iterdir() if (p / "cams").is_dir()):
            link = joined / f"{prefix}_{scene.name}"
            link.symlink_to(scene.resolve(), target_is_directory=True)
    log.info("%s: %d training scenes in %s", stage, len(list(joined.iterdir())), joined)
    return joined


class TimeUp(Exception):
    pass


def seen_extra_data(init_path: Path, extra: list[dict]) -> list[dict]:
    """The extra training scenes (``{"seed", "scenes"}``) the stage's weights have seen: those
    of the stage it starts from (recorded in its checkpoint) and its own."""
    seen = []
    if init_path != RECIPE_EXPORT:
        start = torch.load(init_path, map_location="cpu", weights_only=True)
        seen = list(start.get("meta", {}).get("extra_data") or [])
    own = [{"seed": e["seed"], "scenes": e["scenes"]} for e in extra]
    return seen + [e for e in own if e not in seen]


def start_weights(work: Path, stage: str, conf: dict) -> Path:
    """The weights a stage starts from: the recipe's export, or the ``best.pt`` of the stage
    named by ``init_from``; with ``init_drop_ncc_scales`` that network without those NCC
    point-feature channels (``train.surgery.without_ncc_scales``, written once to
    ``WORK/STAGE/init.pt``), the tensors ``export_campaign.py --drop-ncc-scales`` ships."""
    init = conf.get("init_from", "recipe")
    if init == "recipe":
        return RECIPE_EXPORT
    path = work / init / "best.pt"
    drop = tuple(conf.get("init_drop_ncc_scales", ()))
    if not drop:
        return path
    out = work / stage / "init.pt"
    if not out.exists():
        ck = torch.load(path, map_location="cpu", weights_only=True)
        model = RayMVSNet(ModelConfig.from_dict(ck["model_config"]))
        model.load_state_dict(ck["model"], strict=True)
        model = without_ncc_scales(model, drop)
        start = {"model": model.state_dict(), "model_config": model.config.to_dict()}
        atomic_save_torch(out, {**start, "meta": ck.get("meta", {})})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("stage", help="a table of campaign.toml, e.g. stage1")
    ap.add_argument("--work", type=Path, default=HERE.parent / "runs" / "campaign")
    ap.add_argument("--max-minutes", type=float, help="end this sitting after M minutes")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    conf = tomllib.loads((HERE / "campaign.toml").read_text())[args.stage]
    t0 = time.time()
    train_root, val_root = render_data(args.work)
    extra = conf.get("data", {}).get("extra", [])
    if extra:
        train_root = extra_training_data(args.work, args.stage, train_root, extra)
    init_path = start_weights(args.work, args.stage, conf)
    cfg = TrainConfig.from_dict({**conf["train"], "init_from": str(init_path)})
    model_cfg = ModelConfig.from_dict(conf.get("model", {}))
    run = args.work / args.stage
    meta = {"data_root": str(train_root), "val_root": str(val_root), "layout": "mvsnet",
            "dataset": "synthetic", "campaign_stage": args.stage, "stage_config": conf,
            "extra_data": seen_extra_data(init_path, extra)}  # fmt: skip
    train_set, val_set = build_datasets(train_root, "mvsnet", cfg, val_root)
    trainer = Trainer(run, train_set, val_set, cfg, model_cfg, meta)
    if (run / "last.pt").exists():
        trainer.load(run / "last.pt")
        log.info("%s: resuming at step %d", args.stage, trainer.step)
    deadline = time.time() + 60 * args.max_minutes if args.max_minutes else None

    def on_step(r: dict) -> None:
        if r["step"] % 25 == 0:
            field = f" field {r['err_field_int']:.3f}" if "err_field_int" in r else ""
            log.info(
                "step %d/%d loss %.4f err coarse %.3f final %.3f%s int (%.2f it/s)",
                r["step"], r["total_steps"], r["total"], r["err_coarse_int"],
                r["err_final_int"], field, r["it_s"],
            )  # fmt: skip
        if deadline is not None and time.time() > deadline:
            raise TimeUp

    t1 = time.time()
    finished = False
    try:
        with handle_stop_signals():
            trainer.fit(on_step)
        finished = True
    except (TimeUp, Interrupted, KeyboardInterrupt):
        trainer.save("last.pt")
        log.info("%s: stopped at step %d; rerun to resume", args.stage, trainer.step)
    timings_path = run / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {"sittings": []}
    timings["sittings"].append(
        {"start": time.strftime("%Y-%m-%d %H:%M", time.localtime(t0)),
         "data_s": round(t1 - t0, 1), "train_s": round(time.time() - t1, 1),
         "step": trainer.step, "finished": finished}
    )  # fmt: skip
    timings["train_s_total"] = round(sum(s["train_s"] for s in timings["sittings"]), 1)
    timings_path.write_text(json.dumps(timings, indent=1) + "\n")
    keep = HERE / "campaign" / args.stage
    keep.mkdir(parents=True, exist_ok=True)
    for name in ("last.pt", "best.pt", "log.csv", "val.jsonl", "loss_curve.png", "timings.json",
                 "config.json"):  # fmt: skip
        if (run / name).exists():
            shutil.copy(run / name, keep / name)
    log.info("kept %s in %s", args.stage, keep)


if __name__ == "__main__":
    main()
