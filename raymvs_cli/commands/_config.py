"""The ``--preset`` / ``--set`` options shared by the commands that run the pipeline's stages."""

from __future__ import annotations

from typing import Any

import click

from ..config import PRESETS, ReconstructConfig, preset


def config_options(command):
    """Add ``--preset NAME`` and ``--set KEY=VALUE`` (repeatable) to a click command."""
    command = click.option(
        "--set",
        "settings",
        multiple=True,
        metavar="KEY=VALUE",
        help="Override one setting of the preset (repeatable), e.g. --set max_reproj_error=2: "
        "any field of raymvs_cli/config.py (filter and fusion changes reuse the cached depth "
        "maps).",
    )(command)
    return click.option(
        "--preset",
        "preset_name",
        type=click.Choice(list(PRESETS)),
        default="default",
        show_default=True,
        help="Quality / speed trade-off of all stages.",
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
