"""``raymvs evaluate``: score point clouds (DTU, generic GT cloud, Tanks-style) and depth maps.

Thin wrappers: parse options, read files, call :mod:`raymvs_cli.evaluation`, print a table and
optionally write the numbers as JSON (``--json FILE``, ``--json -`` for stdout).
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from rich.table import Table

from ..core.console import console
from ..core.errors import RaymvsError
from ._evaluate import (
    ALIGN_HELP,
    ERROR_CLOUD_HELP,
    ICP_HELP,
    JSON_HELP,
    align,
    cloud_tables,
    fmt,
    parse_bbox,
    parse_thresholds,
    per_view_table,
    read_points,
    write_error_cloud,
    write_json,
)

# ---- option parsing ------------------------------------------------------------------------


# ---- shared helpers ------------------------------------------------------------------------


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
@click.option("--json", "json_out", metavar="FILE", help=JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=ERROR_CLOUD_HELP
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
    for table in cloud_tables(result, f"DTU scan {scan}: {pred_ply.name}", "mm"):
        console.print(table)
    if error_cloud is not None:
        write_error_cloud(error_cloud, dist, 4.0)
    write_json(json_out, {"pred": pred_ply, **result})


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
    callback=parse_bbox,
    metavar="x0,y0,z0,x1,y1,z1|FILE",
    help="Evaluation box, as 6 numbers or a JSON file with 'bbox' (e.g. gt/meta.json).",
)
@click.option(
    "--thresholds",
    callback=parse_thresholds,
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
@click.option("--align-cams", nargs=2, metavar="EST_DIR GT_DIR", help=ALIGN_HELP)
@click.option("--icp/--no-icp", default=True, help=ICP_HELP)
@click.option("--json", "json_out", metavar="FILE", help=JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=ERROR_CLOUD_HELP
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

    pred = read_points(pred_ply)
    gt = read_points(gt_points)
    spacing = None
    if thresholds is None or max_dist is None or downsample is None or (align_cams and icp):
        try:
            spacing = median_spacing(gt)
        except ValueError as exc:
            raise RaymvsError(f"{gt_points}: cannot derive default thresholds ({exc})") from None
        console.print(f"GT median point spacing s = {spacing:.4g}", highlight=False)
    pred, extra = align(pred, align_cams, gt, icp, bbox, spacing)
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
    for table in cloud_tables(result, f"{pred_ply.name} vs {gt_points.name}", "scene units"):
        console.print(table)
    if error_cloud is not None:
        write_error_cloud(error_cloud, dist, max(thresholds))
    write_json(json_out, {"pred": pred_ply, "gt": gt_points, **result, **extra})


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
@click.option("--align-cams", nargs=2, metavar="EST_DIR GT_DIR", help=ALIGN_HELP)
@click.option("--icp/--no-icp", default=True, help=ICP_HELP)
@click.option("--json", "json_out", metavar="FILE", help=JSON_HELP)
@click.option(
    "--error-cloud", type=click.Path(dir_okay=False, path_type=Path), help=ERROR_CLOUD_HELP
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
    pred = read_points(pred_ply)
    gt = read_points(gt_points)
    volume = read_crop(crop) if crop is not None else None
    box = None  # ICP crop: the crop's box, or the box of the GT points inside a polygon crop
    if volume is not None:
        box = volume.bbox
        if box is None:
            inside = gt[volume.contains(gt)]
            box = np.stack([inside.min(0), inside.max(0)]) if len(inside) else None
    pred, extra = align(pred, align_cams, gt, icp, box)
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
        table.add_row(label, fmt(result[key]))
    table.add_row("prediction points", f"{int(result['n_pred']):,}")
    table.add_row("GT points", f"{int(result['n_gt']):,}")
    console.print(table)
    if error_cloud is not None:
        write_error_cloud(error_cloud, dist, tau)
    write_json(json_out, {"pred": pred_ply, "gt": gt_points, **result, **extra})


# ---- depth ---------------------------------------------------------------------------------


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
    callback=parse_thresholds,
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
    callback=parse_thresholds,
    default="1,2,4",
    show_default=True,
    metavar="a,b,c",
    help="Absolute error thresholds for the '% < t' rows (scene units; DTU: mm).",
)
@click.option("--per-view", is_flag=True, help="Also print one row per view.")
@click.option("--json", "json_out", metavar="FILE", help=JSON_HELP)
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
            console.print(per_view_table(r["per_view"], f"per view: {label}"))
    if plot is not None:
        meta = read_gt_meta(scene) or {}
        units = str(meta.get("units", "scene units"))
        curves = {k: r["curve"] for k, r in results.items()}
        plot_error_curves(plot, curves, title=f"Depth accuracy: {scene.name}", units=units)
        console.print(f"wrote {plot}", highlight=False)
    write_json(json_out, {"scene": scene, "predictions": results})
