"""Options shared by the commands that run the pipeline's stages (reconstruct, depth)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

import click

from ..config import PRESETS, ReconstructConfig, preset


def _use_threads(ctx: click.Context, param: click.Parameter, value: int | None) -> None:
    if value is not None:
        from ..core.threads import use_threads

        use_threads(value)


def threads_option(command):
    """Add ``--threads N`` (torch, OpenCV and COLMAP on N threads; applied while parsing, so the
    command's function does not see it) to a click command."""
    return click.option(
        "--threads",
        type=click.IntRange(1),
        expose_value=False,
        callback=_use_threads,
        help="CPU threads for the network, OpenCV and COLMAP (default: OMP_NUM_THREADS when "
        "set, else all cores).",
    )(command)


def network_options(command):
    """Add ``--weights FILE``, ``--device auto|cpu|cuda`` and ``--threads N`` to a click
    command."""
    command = threads_option(command)
    command = click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default="auto",
        show_default=True,
        help="Where the network runs.",
    )(command)
    return click.option(
        "--weights",
        type=click.Path(path_type=Path),
        help="RayMVSNet weights file (default: the shipped weights).",
    )(command)


def config_options(command):
    """Add ``--max-size``, ``--num-src``, ``--preset NAME`` and ``--set KEY=VALUE``
    (repeatable) to a click command; :func:`build_config` combines them."""
    command = click.option(
        "--set",
        "settings",
        multiple=True,
        metavar="KEY=VALUE",
        help="Override one setting of the preset (repeatable), e.g. --set max_reproj_error=2; "
        "`raymvs settings` lists them all (filter and fusion changes reuse the cached depth "
        "maps).",
    )(command)
    command = click.option(
        "--preset",
        "preset_name",
        type=click.Choice(list(PRESETS)),
        default="default",
        show_default=True,
        help="Quality / speed trade-off of all stages.",
    )(command)
    command = click.option(
        "--num-src",
        type=click.IntRange(1),
        help="Source views per depth map (default: the preset's; 4 in default, 3 in fast).",
    )(command)
    return click.option(
        "--max-size",
        type=click.IntRange(16),
        help="Long side of the network input images (default: the preset's; 1600 in default, 800 "
        "in fast).",
    )(command)


def build_config(
    preset_name: str, settings: tuple[str, ...], **overrides: Any
) -> ReconstructConfig:
    """The preset, then the options given on the command line (None: not given), then the
    ``--set`` texts; a bad setting is a click usage error naming ``--set``."""
    config = preset(preset_name).with_overrides(
        **{k: v for k, v in overrides.items() if v is not None}
    )
    try:
        return config.with_settings(settings)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--set") from None


def command_line() -> str:
    """The command line of this process as a shell would take it (for the run's log)."""
    return shlex.join(["raymvs", *sys.argv[1:]])
