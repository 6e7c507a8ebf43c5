"""What the `raymvs evaluate` commands share: option parsing, reading clouds, the result tables,
the JSON output, the error cloud and the alignment of a cloud made from SfM cameras.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import click
import numpy as np
from rich.table import Table

from ..core.console import console
from ..core.errors import RaymvsError
from ..io.jsonable import jsonable


def floats(text: str, what: str, count: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise click.BadParameter(f"{what} must be comma-separated numbers, got {text!r}") from None
    if count is not None and len(values) != count:
        raise click.BadParameter(f"{what} needs {count} numbers, got {len(values)}")
    if not values or not all(math.isfinite(v) for v in values):
        raise click.BadParameter(f"{what} must be finite numbers, got {text!r}")
    return values


def parse_thresholds(ctx, param, value: str | None) -> list[float] | None:
    if value is None:
        return None
    values = floats(value, "--thresholds")
    if any(v <= 0 for v in values):
        raise click.BadParameter("--thresholds must be positive")
    return values


def parse_bbox(ctx, param, value: str | None) -> np.ndarray | None:
    """``x0,y0,z0,x1,y1,z1`` or a JSON file with ``"bbox": [[min], [max]]`` (gt/meta.json)."""
    if value is None:
        return None
    path = Path(value)
    if path.is_file():
        try:
            box = json.loads(path.read_text(encoding="utf-8"))["bbox"]
            bbox = np.asarray(box, dtype=np.float64).reshape(2, 3)
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise click.BadParameter(f"{path}: no readable 'bbox' [[min], [max]] ({exc})") from None
    else:
        bbox = np.asarray(floats(value, "--bbox", 6)).reshape(2, 3)
    if np.any(bbox[0] > bbox[1]):
        raise click.BadParameter(f"--bbox: min {bbox[0].tolist()} exceeds max {bbox[1].tolist()}")
    return bbox


def read_points(path: Path) -> np.ndarray:
    from ..io.ply import read_ply

    xyz = read_ply(path)["xyz"]
    if len(xyz) == 0:
        raise RaymvsError(f"{path}: the point cloud is empty")
    return xyz


def write_json(target: str | None, result: dict) -> None:
    if target is None:
        return
    text = json.dumps(jsonable(result), indent=2) + "\n"
    if target == "-":
        click.echo(text, nl=False)
    else:
        from ..io.atomic import atomic_write_text

        atomic_write_text(target, text)
        console.print(f"wrote {target}", highlight=False)


def fmt(value) -> str:
    if value is None:
        return "-"
    v = float(value)
    if math.isnan(v):
        return "n/a"
    return f"{v:.4g}"


def cloud_tables(result: dict, title: str, units: str) -> list[Table]:
    """The summary table and the precision / recall / F-score table of a cloud result."""
    main = Table(title=title)
    main.add_column("metric", style="bold")
    main.add_column(f"value ({units})", justify="right")
    rows = [
        ("accuracy (mean)", "accuracy"),
        ("completeness (mean)", "completeness"),
        ("overall", "overall"),
        ("accuracy (median)", "accuracy_median"),
        ("completeness (median)", "completeness_median"),
    ]
    for label, key in rows:
        if key in result:
            main.add_row(label, fmt(result[key]))
    for label, key in (("prediction points", "n_pred"), ("GT points", "n_gt")):
        if key in result:
            main.add_row(label, f"{int(result[key]):,}")
    if "pct_pred_outliers" in result:
        main.add_row(
            f"% prediction beyond {fmt(result['max_dist'])}", fmt(result["pct_pred_outliers"])
        )
    thresholds = [k[len("precision_") :] for k in result if k.startswith("precision_")]
    prf = Table(title="precision / recall / F-score (%)")
    prf.add_column(f"threshold ({units})", justify="right", style="bold")
    for name in ("precision", "recall", "F-score"):
        prf.add_column(name, justify="right")
    for t in thresholds:
        prf.add_row(
            t, *(f"{float(result[f'{k}_{t}']):.2f}" for k in ("precision", "recall", "fscore"))
        )
    return [main, prf] if thresholds else [main]


def write_error_cloud(path: Path, dist, max_err: float) -> None:
    """Prediction coloured by accuracy distance (``path``), GT by completeness (``*_gt.ply``)."""
    from ..io.ply import write_ply
    from ..viz.colormaps import colorize_error

    def colours(d: np.ndarray, used: np.ndarray) -> np.ndarray:
        rgb = colorize_error(np.minimum(d, max_err), max_err)
        rgb[~used] = 128  # not evaluated (outside the mask / plane): grey
        return rgb

    gt_path = path.with_name(f"{path.stem}_gt{path.suffix or '.ply'}")
    write_ply(path, dist.pred_xyz, colours(dist.pred_dist, dist.pred_used))
    write_ply(gt_path, dist.gt_xyz, colours(dist.gt_dist, dist.gt_used))
    console.print(
        f"wrote {path} (prediction, accuracy) and {gt_path} (GT, completeness); "
        f"green 0 -> red >= {max_err:g}",
        highlight=False,
    )


def align(
    pred: np.ndarray,
    align_cams: tuple[str, str] | None,
    gt: np.ndarray,
    icp: bool,
    bbox: np.ndarray | None = None,
    spacing: float | None = None,
) -> tuple[np.ndarray, dict]:
    """``pred`` in GT coordinates: the camera centres' similarity, refined by ICP against
    ``gt`` unless ``icp`` is off (``--no-icp``); the JSON's ``alignment`` entry."""
    if not align_cams:
        return pred, {}
    from ..evaluation.align import align_cams as align
    from ..evaluation.align import apply_similarity
    from ..evaluation.icp import align_to_gt, describe_correction

    T_cams, info = align(*align_cams)
    console.print(
        f"aligned with {int(info['n_cams'])} cameras: scale {info['scale']:.6g}, "
        f"centre residual rms {info['rms']:.4g}, max {info['max']:.4g}",
        highlight=False,
    )
    with console.status("refining the alignment by ICP against the GT cloud"):
        T, icp_info = align_to_gt(pred, T_cams, gt, icp=icp, bbox=bbox, spacing=spacing)
    console.print(describe_correction(icp_info), highlight=False)
    alignment = {"gt_from_est": T, "gt_from_est_cameras": T_cams, **info, "icp": icp_info}
    return apply_similarity(pred, T), {"alignment": alignment}


JSON_HELP = "Also write the numbers as JSON to FILE ('-' = stdout)."


ERROR_CLOUD_HELP = (
    "Write the prediction coloured by accuracy distance to OUT.ply and the GT coloured by "
    "completeness distance to OUT_gt.ply (green 0, red >= the largest threshold or tau; grey: "
    "not evaluated)."
)


ALIGN_HELP = (
    "Align the prediction to GT first: similarity from the camera centres of EST_DIR to GT_DIR "
    "(MVSNet cams folders, matched by file name), refined by scaled ICP of the prediction "
    "against the GT cloud (see --no-icp)."
)


ICP_HELP = (
    "With --align-cams: refine the camera centres' similarity by scaled ICP against the GT "
    "cloud (default), or keep it as it is (--no-icp). The correction is printed and written to "
    "the JSON ('alignment' -> 'icp')."
)


def per_view_table(per_view: dict[str, dict], title: str) -> Table:
    """One row per view, one column per metric."""
    from ..evaluation.metrics import format_metric, label_metric

    keys = list(next(iter(per_view.values())))
    table = Table(title=title)
    table.add_column("view", style="bold", no_wrap=True)
    for k in keys:
        table.add_column(label_metric(k), justify="right")
    for name, m in per_view.items():
        table.add_row(name, *(format_metric(k, m.get(k)) for k in keys))
    return table
