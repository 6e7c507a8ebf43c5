"""The generated documents (docs/cli.md, docs/settings.md) match the code, and
`raymvs settings` lists every field of every config section."""

import dataclasses

from click.testing import CliRunner

from raymvs_cli import cli_docs as docs
from raymvs_cli.commands.settings import command as settings_command
from raymvs_cli.config import SECTIONS, ReconstructConfig


def test_generated_documents_are_current():
    for path, text in docs.generated().items():
        assert path.is_file(), f"{path} missing: run python -m raymvs_cli.cli_docs"
        assert path.read_text(encoding="utf-8") == text, (
            f"{path} is out of date: run python -m raymvs_cli.cli_docs"
        )


def test_settings_lists_every_field_of_every_section_with_a_meaning():
    config = ReconstructConfig()
    result = CliRunner().invoke(settings_command, ["--json"])
    assert result.exit_code == 0, result.output
    import json

    rows = json.loads(result.output)
    listed = {(r["section"], r["key"]) for r in rows}
    fields = {(s, f.name) for s in SECTIONS for f in dataclasses.fields(getattr(config, s))}
    assert listed == fields
    assert all(r["doc"] for r in rows), [r["key"] for r in rows if not r["doc"]]


def test_settings_of_one_key_and_of_a_preset():
    result = CliRunner().invoke(settings_command, ["--preset", "fast", "max_size"])
    assert result.exit_code == 0, result.output
    assert "fast preset: 800" in result.output and "Long side" in result.output
    bad = CliRunner().invoke(settings_command, ["max_sise"])
    assert bad.exit_code != 0 and "unknown setting 'max_sise'" in str(bad.exception)
