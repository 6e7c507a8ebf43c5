"""``raymvs evaluate``: score point clouds (DTU, generic GT cloud, Tanks-style) and depth maps.

Thin wrappers: parse options, read files, call :mod:`raymvs_cli.evaluation`, print a table and
optionally write the numbers as JSON (``--json FILE``, ``--json -`` for stdout).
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

# ---- option parsing ------------------------------------------------------------------------


def _floats(text: str, what: str, count: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise click.BadParameter(f"{what} must be comma-separated numbers, got {text!r}") from None
    if count is not None and len(values) != count:
        raise click.BadParameter(f"{what} needs {count} numbers, got {len(values)}")
    if not values or not all(math.isfinite(v) for v in values):
        raise click.BadParameter(f"{what} must be finite numbers, got {text!r}")
    return values


def _parse_thresholds(ctx, param, value: str | None) -> list[float] | None:
    if value is None:
        return None
    values = _floats(value, "--thresholds")
    if any(v <= 0 for v in values):
        raise click.BadParameter("--thresholds must be positive")
    return values


def _parse_bbox(ctx, param, value: str | None) -> np.ndarray | None:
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
        bbox = np.asarray(_floats(value, "--bbox", 6)).reshape(2, 3)
    if np.any(bbox[0] > bbox[1]):
        raise click.BadParameter(f"--bbox: min {bbox[0].tolist()} exceeds max {bbox[1].tolist()}")
    return bbox


# ---- shared helpers ------------------------------------------------------------------------


def _read_points(path: Path) -> np.ndarray:
    from ..io.ply import read_ply

    xyz = read_ply(path)["xyz"]
    if len(xyz) == 0:
        raise RaymvsError(f"{path}: the point cloud is empty")
    return xyz


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None  # JSON has no NaN / inf
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_json(target: str | None, result: dict) -> None:
    if target is None:
        return
    text = json.dumps(_jsonable(result), indent=2) + "\n"
    if target == "-":
        click.echo(text, nl=False)
    else:
        from ..io.atomic import atomic_write_text

        atomic_write_text(target, text)
        console.print(f"wrote {target}", highlight=False)


def _fmt(value) -> str:
    if value is None:
        return "-"
    v = float(value)
    if math.isnan(v):
        return "n/a"
    return f"{v:.4g}"


def _cloud_tables(result: dict, title: str, units: str) -> list[Table]:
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
            main.add_row(label, _fmt(result[key]))
    for label, key in (("prediction points", "n_pred"), ("GT points", "n_gt")):
        if key in result:
            main.add_row(label, f"{int(result[key]):,}")
    if "pct_pred_outliers" in result:
        main.add_row(
            f"% prediction beyond {_fmt(result['max_dist'])}", _fmt(result["pct_pred_outliers"])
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


def _write_error_cloud(path: Path, dist, max_err: float) -> None:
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


def _align(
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


_JSON_HELP = "Also write the numbers as JSON to FILE ('-' = stdout)."
_ERROR_CLOUD_HELP = (
    "Write the prediction coloured by accuracy distance to OUT.ply and the GT coloured by "
    "completeness distance to OUT_gt.ply (green 0, red >= the largest threshold or tau; grey: "
    "not evaluated)."
)
_ALIGN_HELP = (
    "Align the prediction to GT first: similarity from the camera centres of EST_DIR to GT_DIR "
    "(MVSNet cams folders, matched by file name), refined by scaled ICP of the prediction "
    "against the GT cloud (see --no-icp)."
)
_ICP_HELP = (
    "With --align-cams: refine the camera centres' similarity by scaled ICP against the GT "
    "cloud (default), or keep it as it is (--no-icp). The correction is printed and written to "
    "the JSON ('alignment' -> 'icp')."
)


@click.group("evaluate")
def command() -> None:
    """Score a reconstruction against ground truth (point clouds or depth maps)."""


# ---- dtu -----------------------------------------------------------------------------------


@command.command("dtu", short_help="Official DTU protocol (ObsMask, plane, STL points).")
@click.argument("pred_ply", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--scan", type=int, required=True, help="DTU scan number (e.g. 24).")
@click.option(
    "--gt-dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    required=True,
    help="Folder with ObsMask/ and Points/stl/ (DTU 'SampleSet/MVS Data').",
)
@click.option("--json", "json_out", metavar="FILE", help=_JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=_ERROR_CLOUD_HELP
)
def dtu_command(
    pred_ply: Path, scan: int, gt_dir: Path, json_out: str | None, error_cloud: Path | None
) -> None:
    """Official DTU protocol: accuracy, completeness, overall (mm), P/R/F at 0.5-4 mm.

    The prediction is reduced to 0.2 mm spacing; accuracy uses predicted points inside the
    observability mask, completeness the STL points above the ground plane; means over
    distances below 20 mm.
    """
    from ..evaluation.dtu import evaluate_dtu

    with console.status(f"evaluating {pred_ply.name} on DTU scan {scan}"):
        result, dist = evaluate_dtu(pred_ply, scan, gt_dir, return_distances=True)
    for table in _cloud_tables(result, f"DTU scan {scan}: {pred_ply.name}", "mm"):
        console.print(table)
    if error_cloud is not None:
        _write_error_cloud(error_cloud, dist, 4.0)
    _write_json(json_out, {"pred": pred_ply, **result})


# ---- cloud ---------------------------------------------------------------------------------


@command.command("cloud", short_help="Accuracy / completeness / F-score against a GT cloud.")
@click.argument("pred_ply", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--gt-points",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="GT point cloud (PLY), e.g. a synthetic scene's gt/points.ply.",
)
@click.option(
    "--bbox",
    callback=_parse_bbox,
    metavar="x0,y0,z0,x1,y1,z1|FILE",
    help="Evaluation box, as 6 numbers or a JSON file with 'bbox' (e.g. gt/meta.json).",
)
@click.option(
    "--thresholds",
    callback=_parse_thresholds,
    metavar="a,b,c",
    help="P/R/F thresholds in scene units [default: 2.5, 5, 10, 20 x the GT spacing].",
)
@click.option(
    "--max-dist",
    type=float,
    help="Outlier cut for the means [default: 100 x the GT spacing].",
)
@click.option(
    "--downsample",
    type=float,
    help="Minimum spacing of the prediction [default: 0.5 x the GT spacing; 0 = off].",
)
@click.option("--align-cams", nargs=2, metavar="EST_DIR GT_DIR", help=_ALIGN_HELP)
@click.option("--icp/--no-icp", default=True, help=_ICP_HELP)
@click.option("--json", "json_out", metavar="FILE", help=_JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=_ERROR_CLOUD_HELP
)
def cloud_command(
    pred_ply: Path,
    gt_points: Path,
    bbox: np.ndarray | None,
    thresholds: list[float] | None,
    max_dist: float | None,
    downsample: float | None,
    align_cams: tuple[str, str] | None,
    icp: bool,
    json_out: str | None,
    error_cloud: Path | None,
) -> None:
    """Accuracy / completeness / F-score of PRED_PLY against a GT cloud (DTU-style, any units).

    Values not given default to multiples of the GT cloud's median nearest-neighbour spacing s:
    thresholds 2.5, 5, 10, 20 s and outlier cut 100 s (DTU's 0.5-4 mm and 20 mm for s = 0.2 mm),
    prediction downsampled to 0.5 s. Points outside --bbox are ignored.
    """
    from ..evaluation.cloud import (
        RELATIVE_DOWNSAMPLE,
        RELATIVE_MAX_DIST,
        RELATIVE_THRESHOLDS,
        evaluate_cloud,
        median_spacing,
    )

    pred = _read_points(pred_ply)
    gt = _read_points(gt_points)
    spacing = None
    if thresholds is None or max_dist is None or downsample is None or (align_cams and icp):
        try:
            spacing = median_spacing(gt)
        except ValueError as exc:
            raise RaymvsError(f"{gt_points}: cannot derive default thresholds ({exc})") from None
        console.print(f"GT median point spacing s = {spacing:.4g}", highlight=False)
    pred, extra = _align(pred, align_cams, gt, icp, bbox, spacing)
    if thresholds is None:
        thresholds = [float(f"{spacing * r:.3g}") for r in RELATIVE_THRESHOLDS]
    if max_dist is None:
        max_dist = spacing * RELATIVE_MAX_DIST
    if downsample is None:
        downsample = spacing * RELATIVE_DOWNSAMPLE
    with console.status(f"evaluating {pred_ply.name}"):
        result, dist = evaluate_cloud(
            pred,
            gt,
            bbox=bbox,
            thresholds=thresholds,
            max_dist=max_dist,
            downsample=downsample,
            return_distances=True,
        )
    if spacing is not None:
        result["gt_spacing"] = spacing
    for table in _cloud_tables(result, f"{pred_ply.name} vs {gt_points.name}", "scene units"):
        console.print(table)
    if error_cloud is not None:
        _write_error_cloud(error_cloud, dist, max(thresholds))
    _write_json(json_out, {"pred": pred_ply, "gt": gt_points, **result, **extra})


# ---- tanks ---------------------------------------------------------------------------------


@command.command("tanks", short_help="Tanks-style P/R/F at tau in a crop (not official).")
@click.argument("pred_ply", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--gt-points",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="GT point cloud (PLY) in the frame of the prediction.",
)
@click.option("--tau", type=float, required=True, help="Distance threshold (scene units).")
@click.option(
    "--crop",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Crop volume: the official {scene}.json polygon volume or a JSON with 'bbox'.",
)
@click.option("--voxel", type=float, help="Thinning voxel size for both clouds [default: tau].")
@click.option("--align-cams", nargs=2, metavar="EST_DIR GT_DIR", help=_ALIGN_HELP)
@click.option("--icp/--no-icp", default=True, help=_ICP_HELP)
@click.option("--json", "json_out", metavar="FILE", help=_JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=_ERROR_CLOUD_HELP
)
def tanks_command(
    pred_ply: Path,
    gt_points: Path,
    tau: float,
    crop: Path | None,
    voxel: float | None,
    align_cams: tuple[str, str] | None,
    icp: bool,
    json_out: str | None,
    error_cloud: Path | None,
) -> None:
    """Tanks-and-Temples style precision / recall / F-score at TAU inside a crop volume.

    NOT the official benchmark numbers: those need the official alignment / trajectory files
    ({scene}_trans.txt, *_COLMAP_SfM.log), which this command does not read. Give it clouds
    already in the GT frame, or use --align-cams (camera centres, then ICP refinement against
    the GT points near the crop, as the official protocol refines its alignment).
    """
    from ..evaluation.tanks import evaluate_tanks, read_crop

    if not tau > 0:
        raise click.BadParameter("--tau must be positive")
    pred = _read_points(pred_ply)
    gt = _read_points(gt_points)
    volume = read_crop(crop) if crop is not None else None
    box = None  # ICP crop: the crop's box, or the box of the GT points inside a polygon crop
    if volume is not None:
        box = volume.bbox
        if box is None:
            inside = gt[volume.contains(gt)]
            box = np.stack([inside.min(0), inside.max(0)]) if len(inside) else None
    pred, extra = _align(pred, align_cams, gt, icp, box)
    with console.status(f"evaluating {pred_ply.name}"):
        result, dist = evaluate_tanks(
            pred, gt, tau=tau, crop=volume, voxel=voxel, return_distances=True
        )
    table = Table(title=f"{pred_ply.name} vs {gt_points.name} at tau = {tau:g} (not official)")
    table.add_column("metric", style="bold")
    table.add_column("value", justify="right")
    for label, key in (
        ("precision (%)", "precision"),
        ("recall (%)", "recall"),
        ("F-score (%)", "fscore"),
        ("accuracy median", "accuracy_median"),
        ("completeness median", "completeness_median"),
    ):
        table.add_row(label, _fmt(result[key]))
    table.add_row("prediction points", f"{int(result['n_pred']):,}")
    table.add_row("GT points", f"{int(result['n_gt']):,}")
    console.print(table)
    if error_cloud is not None:
        _write_error_cloud(error_cloud, dist, tau)
    _write_json(json_out, {"pred": pred_ply, "gt": gt_points, **result, **extra})


# ---- depth ---------------------------------------------------------------------------------


def _per_view_table(per_view: dict[str, dict], title: str) -> Table:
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


@command.command("depth", short_help="Depth-map errors and accuracy curves vs GT depth.")
@click.argument(
    "pred_dirs",
    nargs=-1,
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
)
@click.option(
    "--scene",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    required=True,
    help="Scene in MVSNet layout with GT depth maps depths/{id:08d}.pfm.",
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Write the accuracy curves (PNG).",
)
@click.option(
    "--thresholds",
    callback=_parse_thresholds,
    metavar="a,b,c",
    help="Curve thresholds in scene units [default: log grid, 0.05-10 coarse intervals].",
)
@click.option(
    "--error-maps",
    type=click.Path(file_okay=False, path_type=Path),
    help="Write error maps {name}_error.png here (a sub-folder per PRED_DIR if several).",
)
@click.option(
    "--abs-thresholds",
    callback=_parse_thresholds,
    default="1,2,4",
    show_default=True,
    metavar="a,b,c",
    help="Absolute error thresholds for the '% < t' rows (scene units; DTU: mm).",
)
@click.option("--per-view", is_flag=True, help="Also print one row per view.")
@click.option("--json", "json_out", metavar="FILE", help=_JSON_HELP)
def depth_command(
    pred_dirs: tuple[Path, ...],
    scene: Path,
    plot: Path | None,
    thresholds: list[float] | None,
    error_maps: Path | None,
    abs_thresholds: list[float],
    per_view: bool,
    json_out: str | None,
) -> None:
    """Depth-map errors of one or more folders of {name}.pfm predictions against GT depth.

    Interval metrics use the coarse interval (depth_max - depth_min) / 47 of each view's cam
    file (RayMVSNet's 48 coarse planes). The curve (paper Figure 8) is the percentage of pixels
    with error below each threshold, one line per PRED_DIR.
    """
    from ..evaluation.depth_eval import evaluate_depth_dir, plot_error_curves
    from ..evaluation.metrics import format_depth_table
    from ..io.scene import read_gt_meta

    labels = [p.name or str(p) for p in pred_dirs]
    if len(set(labels)) != len(labels):
        labels = [str(p) for p in pred_dirs]
    results: dict[str, dict] = {}
    for label, pred_dir in zip(labels, pred_dirs, strict=True):
        maps = None
        if error_maps is not None:
            maps = error_maps / label if len(pred_dirs) > 1 else error_maps
        with console.status(f"evaluating {pred_dir}"):
            results[label] = evaluate_depth_dir(
                pred_dir, scene, thresholds, abs_thresholds=abs_thresholds, error_png_dir=maps
            )
        thresholds = results[label]["curve"]["thresholds"]  # same grid for every curve
    console.print(
        format_depth_table({k: r["overall"] for k, r in results.items()}, title=f"depth: {scene}")
    )
    if per_view:
        for label, r in results.items():
            console.print(_per_view_table(r["per_view"], f"per view: {label}"))
    if plot is not None:
        meta = read_gt_meta(scene) or {}
        units = str(meta.get("units", "scene units"))
        curves = {k: r["curve"] for k, r in results.items()}
        plot_error_curves(plot, curves, title=f"Depth accuracy: {scene.name}", units=units)
        console.print(f"wrote {plot}", highlight=False)
    _write_json(json_out, {"scene": scene, "predictions": results})
