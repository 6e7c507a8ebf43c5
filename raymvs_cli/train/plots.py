"""``loss_curve.png`` of a run folder: training loss terms and train / validation depth error."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from ..io.atomic import atomic_write


def plot_loss_curve(run_dir: Path) -> Path:
    """loss_curve.png from log.csv (training terms) and val.jsonl (validation MAE)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(run_dir / "log.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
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
        with open(val_path) as fh:
            recs = [json.loads(x) for x in fh if x.strip()]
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
