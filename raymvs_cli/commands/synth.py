"""``raymvs synth``: render synthetic scenes with exact ground truth (MVSNet or DTU layout)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ..core.console import RichProgress, console


def _parse_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    parts = value.lower().replace(" ", "").split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        width = height = -1
    if len(parts) != 2 or width < 8 or height < 8 or width > 16384 or height > 16384:
        raise click.BadParameter(f"expected WIDTHxHEIGHT like 640x512 (8 to 16384), got {value!r}")
    return width, height


@click.command("synth")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--scenes",
    "n_scenes",
    type=click.IntRange(1),
    default=1,
    show_default=True,
    help="Number of scenes to render.",
)
@click.option(
    "--views", type=click.IntRange(1), default=49, show_default=True, help="Views per scene."
)
@click.option(
    "--size",
    callback=_parse_size,
    default="640x512",
    show_default=True,
    help="Image size WIDTHxHEIGHT.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Data set seed; scene i uses seed * 100003 + i.",
)
@click.option(
    "--layout",
    type=click.Choice(["mvsnet", "dtu"]),
    default="mvsnet",
    show_default=True,
    help="On-disk layout: one MVSNet scene folder per scene, or a DTU training root.",
)
@click.option(
    "--camera-layout",
    type=click.Choice(["dtu", "orbit", "forward", "random"]),
    default="dtu",
    show_default=True,
    help="Camera arrangement of each scene.",
)
@click.option(
    "--supersample",
    type=click.IntRange(1, 4),
    default=2,
    show_default=True,
    help="Anti-aliasing: up to NxN extra rays in pixels that need them.",
)
@click.option(
    "--workers",
    type=click.IntRange(1),
    default=1,
    show_default=True,
    help="Scenes rendered in parallel processes (same results as 1).",
)
@click.option(
    "--texture-split",
    type=click.Choice(["all", "train", "test"]),
    default="all",
    show_default=True,
    help="Photo textures: all, the training 75 %, or held-out ones.",
)
@click.option("--no-gt-points", is_flag=True, help="Skip the GT point cloud (faster, smaller).")
@click.option("--overwrite", is_flag=True, help="Re-render scenes that are already complete.")
def command(
    out: Path,
    n_scenes: int,
    views: int,
    size: tuple[int, int],
    seed: int,
    layout: str,
    camera_layout: str,
    supersample: int,
    workers: int,
    texture_split: str,
    no_gt_points: bool,
    overwrite: bool,
) -> None:
    """Render synthetic object-on-table scenes with exact GT depth into OUT.

    Each scene: 3-8 textured objects on a table with a backdrop, photo-like images under
    per-view lighting, GT depth maps, cameras, pair.txt and a GT point cloud. Scenes already
    complete in OUT are skipped (rerun to resume) unless --overwrite.
    """
    from ..synthetic.dataset import generate_dataset
    from ..synthetic.generate import SynthConfig

    width, height = size
    cfg = SynthConfig(
        views=views,
        width=width,
        height=height,
        layout=camera_layout,
        supersample=supersample,
        texture_split=texture_split,
        gt_points=not no_gt_points,
    )
    t0 = time.perf_counter()
    with RichProgress() as progress:
        paths = generate_dataset(
            out, n_scenes, seed, cfg, layout=layout, workers=workers, progress=progress,
            overwrite=overwrite,
        )  # fmt: skip
    seconds = time.perf_counter() - t0
    where = out if layout == "dtu" else (paths[0].parent if paths else out)
    console.print(
        f"[green]synth[/]: {n_scenes} scene(s) x {views} views ({width}x{height}, "
        f"{layout} layout) in {where} - {seconds:.1f} s"
    )
