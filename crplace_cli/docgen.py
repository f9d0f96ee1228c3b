"""Write docs/cli.md, the CLI reference, from the commands' own `--help` (kept in sync by a test).

    python -m crplace_cli.docgen            # rewrite docs/cli.md
"""
from __future__ import annotations

import sys
from pathlib import Path

import click


def cli_reference() -> str:
    from .cli import cli

    parts = ["# crplace command reference", "",
             "Generated from `--help` by `python -m crplace_cli.docgen`; `tests/test_docs.py` checks it is current.", ""]
    ctx = click.Context(cli, info_name="crplace", terminal_width=100, **cli.context_settings)
    parts += ["## crplace", "", "```text", cli.get_help(ctx).rstrip(), "```", ""]
    for name in sorted(cli.commands):
        cmd = cli.commands[name]
        sub = click.Context(cmd, info_name=name, parent=ctx)
        parts += [f"## crplace {name}", "", "```text", cmd.get_help(sub).rstrip(), "```", ""]
    return "\n".join(parts)


def main(out: str = "docs/cli.md") -> None:
    Path(out).write_text(cli_reference())
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main(*sys.argv[1:])
