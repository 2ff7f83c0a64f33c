"""docs/cli.md is the command line as the click commands describe it, never stale."""

from pathlib import Path

from sbi_grasp.cli import main
from sbi_grasp.cli_reference import REFERENCE, markdown

REPO = Path(__file__).resolve().parents[2]


def test_the_reference_is_the_commands_own():
    text = markdown()
    assert (REPO / REFERENCE).read_text() == text, (
        "docs/cli.md is stale: run `python -m sbi_grasp.cli_reference`")
    for name, command in main.commands.items():
        assert f"## `sbi-grasp {name}`" in text
        for param in command.params:
            for opt in getattr(param, "opts", []):
                if opt.startswith("--"):
                    assert f"`{opt}" in text or f" {opt}" in text, (name, opt)
