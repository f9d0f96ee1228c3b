"""The `crplace` command: a click group; each subcommand lives in a `cmd_*.py` module.

Commands only parse arguments, call one pipeline step and print. Heavy imports (torch, faiss,
h5py) happen inside the commands so that `crplace --help` stays fast.
"""
from __future__ import annotations

import click

from . import __version__
from .common import common_options

EPILOG = """\b
Typical session:
  crplace synth city --preset demo          # or use a real nuScenes download
  crplace preprocess city --version v1.0-mini -o cache
  crplace train cache -o run
  crplace build-db cache --set database --checkpoint run/best.pt -o map.h5
  crplace build-db cache --set test --checkpoint run/best.pt -o queries.h5
  crplace query map.h5 queries.h5 --top-k 5
  crplace eval map.h5 queries.h5 --by-condition --pr-curve pr.png
"""


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}, epilog=EPILOG)
@click.version_option(__version__, "--version", prog_name="crplace")
@common_options
def cli():
    """crplace: camera-radar place recognition (CRPlace) on nuScenes-format data.

    Build a descriptor database from a map run, query it with new scans, and score the results
    with Recall@N, max F1 and AP. Data goes to stdout, logs and progress to stderr.
    """


def _register_all() -> None:
    from . import cmd_data, cmd_db, cmd_show, cmd_synth, cmd_train

    for mod in (cmd_synth, cmd_data, cmd_train, cmd_db, cmd_show):
        mod.register(cli)


_register_all()


def main() -> None:
    cli(prog_name="crplace")


if __name__ == "__main__":
    main()
