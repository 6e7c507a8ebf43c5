"""``raymvs settings [KEY]``: every ``--set`` key with its type, default and meaning."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import click

from ..config import PRESETS, SECTIONS, ReconstructConfig, preset
from ..core.console import out
from ..core.errors import RaymvsError
from ..core.settings import field_docs, type_text


@dataclasses.dataclass(frozen=True)
class SettingInfo:
    """One ``--set`` key: its section, type, value in a preset and docstring."""

    key: str
    section: str
    type: str
    value: Any
    doc: str

    @property
    def summary(self) -> str:
        """The docstring's first sentence (or line), for a one-line listing."""
        text = " ".join(self.doc.split())
        end = text.find(". ")
        return text if end < 0 else text[: end + 1]


def setting_infos(config: ReconstructConfig) -> list[SettingInfo]:
    """Every field of every section of ``config``, in the sections' order (the pipeline's)."""
    infos = []
    for section in SECTIONS:
        part = getattr(config, section)
        docs = field_docs(type(part))
        for f in dataclasses.fields(part):
            infos.append(
                SettingInfo(f.name, section, type_text(f.type), getattr(part, f.name), docs[f.name])
            )
    return infos


def value_text(value: Any) -> str:
    """A value as ``--set`` takes it (``true``, ``none``, ``1.5``, ``auto``)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(value_text(v) for v in value)
    return str(value)


@click.command("settings")
@click.argument("key", required=False)
@click.option(
    "--preset",
    "preset_name",
    type=click.Choice(list(PRESETS)),
    default="default",
    show_default=True,
    help="Show this preset's values.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the settings as JSON.")
def command(key: str | None, preset_name: str, as_json: bool) -> None:
    """List the settings that `--set KEY=VALUE` changes, or explain one KEY.

    Each setting belongs to one stage (sfm, view_selection, depth_range, depth, filter,
    fusion); its value is the preset's. Settings of the filter and fusion reuse the cached
    depth maps when changed.
    """
    infos = setting_infos(preset(preset_name))
    if key is not None:
        wanted = key.replace("-", "_")
        infos = [i for i in infos if i.key == wanted]
        if not infos:
            raise RaymvsError(f"unknown setting {key!r}; `raymvs settings` lists them all")
    if as_json:
        rows = [{**dataclasses.asdict(i), "value": i.value} for i in infos]
        out.print_json(json.dumps(rows, default=str))
        return
    if key is not None:
        info = infos[0]
        out.print(f"[bold]{info.key}[/] ({info.section}, {info.type})", highlight=False)
        out.print(f"{preset_name} preset: {value_text(info.value)}", highlight=False)
        out.print(" ".join(info.doc.split()), highlight=False, markup=False)
        return
    section = None
    for info in infos:
        if info.section != section:
            section = info.section
            out.print(f"[bold]{section}[/]", highlight=False)
        out.print(
            f"  [cyan]{info.key}[/] = {value_text(info.value)}  [dim]({info.type})[/]",
            highlight=False,
        )
        out.print(f"      {info.summary}", highlight=False, markup=False)
