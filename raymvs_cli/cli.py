"""The ``raymvs`` command line: a thin click group over the library.

Each command lives in ``raymvs_cli/commands/<name>.py`` and exposes a click command named
``command``; they are imported lazily so that ``raymvs --help`` stays fast (torch is heavy).
Errors: a :class:`RaymvsError` (or any other exception) becomes one line on stderr and exit
status 1; Ctrl-C exits with 130. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import importlib
import sys

import click

from . import __version__
from .console import console, setup_logging
from .errors import RaymvsError

# command name -> one-line help shown by `raymvs --help` (module raymvs_cli.commands.<name>)
COMMANDS: dict[str, str] = {
    "reconstruct": "Photos -> SfM -> RayMVSNet depth maps -> fused coloured point cloud (PLY).",
    "depth": "Predict one view's depth map and plot the implicit field along chosen rays.",
    "train": "Train RayMVSNet on the DTU training layout or on synthetic scenes.",
    "synth": "Render synthetic scenes with exact ground truth (MVSNet or DTU layout).",
    "evaluate": "Score a reconstruction against ground truth (DTU, GT cloud, Tanks, depth maps).",
    "view": "Render a point cloud to a PNG (or open an interactive window).",
}

_state = {"debug": False}


class LazyGroup(click.Group):
    """A click group that imports a command's module only when that command runs."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module = importlib.import_module(f"raymvs_cli.commands.{name.replace('-', '_')}")
        return module.command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, text) for name, text in COMMANDS.items()])


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="raymvs")
@click.option("--debug", is_flag=True, help="Show full tracebacks and debug logging.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors, no progress bars.")
def cli(debug: bool, quiet: bool) -> None:
    """raymvs: photos -> cameras -> RayMVSNet depth maps -> fused coloured point cloud."""
    _state["debug"] = debug
    setup_logging(verbose=debug, quiet=quiet)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: run the group and turn errors into one-line messages."""
    if "--debug" in (argv if argv is not None else sys.argv[1:]):
        _state["debug"] = True
    try:
        cli.main(args=argv, prog_name="raymvs", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Abort as exc:
        # click turns Ctrl-C into Abort; keep the resumable-work message for it
        if isinstance(exc.__context__, KeyboardInterrupt):
            console.print(
                "[yellow]interrupted[/]: finished work is kept; rerun the command to resume"
            )
        else:
            console.print("[red]error:[/] aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        if _state["debug"]:
            raise
        console.print("[yellow]interrupted[/]: finished work is kept; rerun the command to resume")
        sys.exit(130)
    except RaymvsError as exc:
        if _state["debug"]:
            raise
        console.print(f"[red]error:[/] {exc}", markup=True, highlight=False, soft_wrap=True)
        sys.exit(1)
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if _state["debug"]:
            raise
        console.print(
            f"[red]error:[/] {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
            highlight=False,
            soft_wrap=True,
        )
        sys.exit(1)


if __name__ == "__main__":
    main()
