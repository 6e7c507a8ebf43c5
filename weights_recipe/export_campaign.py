"""Export a campaign stage's checkpoint as an inference weights file.

    .venv/bin/python weights_recipe/export_campaign.py runs/campaign/stage2/last.pt OUT.pt \
        [--meta-from weights_recipe/campaign/recipe_export.pt] [--stages stage1 stage2]
        [--drop-ncc-scales 4]

The weights file holds the checkpoint's inference weights (the EMA average) and model config, and
the metadata of ``--meta-from`` (the recipe's export: its data seeds let the benchmarks check
that their scenes are held out) with the campaign's added: the stages, the checkpoint's step,
its validation history and the stage's configuration. ``--drop-ncc-scales`` leaves out NCC
point-feature channels that training left unused (``train.surgery.without_ncc_scales``: the network
with those channels' weights at zero, without their cost).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from raymvs_cli.models.config import ModelConfig  # noqa: E402
from raymvs_cli.models.raymvsnet import RayMVSNet  # noqa: E402
from raymvs_cli.train.surgery import without_ncc_scales  # noqa: E402
from raymvs_cli.weights import export_weights, read_weights_file  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--meta-from", type=Path, default=HERE / "campaign" / "recipe_export.pt")
    ap.add_argument("--stages", nargs="+", default=["stage1", "stage2"])
    ap.add_argument("--drop-ncc-scales", nargs="+", type=int, default=[], metavar="SCALE")
    args = ap.parse_args()
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    model = RayMVSNet(ModelConfig.from_dict(ck["model_config"]))
    model.load_state_dict(ck["model"], strict=True)
    if args.drop_ncc_scales:
        model = without_ncc_scales(model, tuple(args.drop_ncc_scales))
    meta = dict(read_weights_file(args.meta_from)["meta"])
    meta["campaign"] = {
        "stages": args.stages,
        "command": "python weights_recipe/campaign.py STAGE",
        "step": ck["step"],
        "val_history": ck.get("history", []),
        "stage_config": ck.get("meta", {}).get("stage_config"),
        "dropped_ncc_scales": args.drop_ncc_scales,
    }
    extra = ck.get("meta", {}).get("extra_data") or []
    if extra:  # scenes beyond the recipe's, which the benchmarks must also keep out
        meta["extra_training_data"] = extra
    export_weights(args.out, model, meta)
    print(f"exported {args.out} (step {ck['step']})")


if __name__ == "__main__":
    main()
