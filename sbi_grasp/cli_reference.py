"""The command-line reference, ``docs/cli.md``, written from the click commands themselves.

    python -m sbi_grasp.cli_reference          # rewrites docs/cli.md

A test compares the file with :func:`markdown`, so the reference cannot go stale.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

__all__ = ["markdown", "REFERENCE"]

#: Where the reference lives, relative to the repository root.
REFERENCE = Path("docs") / "cli.md"


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _command(ctx: click.Context, command: click.Command, title: str) -> list[str]:
    lines = [f"## `{title}`", "", f"`{title} {' '.join(command.collect_usage_pieces(ctx))}`", ""]
    for part in (command.help or "").split("\n\n"):
        if part.strip():
            lines += [" ".join(part.split()), ""]
    rows = [p.get_help_record(ctx) for p in command.get_params(ctx)]
    rows = [r for r in rows if r is not None]
    if rows:
        lines += ["| option | what it does |", "| --- | --- |"]
        lines += [f"| `{_cell(opt)}` | {_cell(what)} |" for opt, what in rows]
        lines.append("")
    return lines


def markdown() -> str:
    """The reference of ``sbi-grasp`` and every command, as Markdown."""
    from sbi_grasp.cli import main

    root = click.Context(main, info_name="sbi-grasp", **main.context_settings)
    lines = ["# The `sbi-grasp` command line", "",
             "Written from the commands by `python -m sbi_grasp.cli_reference`; "
             "`sbi-grasp COMMAND --help` prints the same.", ""]
    lines += _command(root, main, "sbi-grasp")
    for name in sorted(main.commands):
        command = main.commands[name]
        ctx = click.Context(command, info_name=name, parent=root, **command.context_settings)
        lines += _command(ctx, command, f"sbi-grasp {name}")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]
    path = root / REFERENCE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(markdown())
    tmp.replace(path)
    print(f"written to {path}")
