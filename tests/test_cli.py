"""CLI conventions shared by every subcommand (version, help, exit codes, error lines)."""
import re
import subprocess
import sys
from pathlib import Path

import click
from click.testing import CliRunner

from crplace_cli import __version__
from crplace_cli.cli import cli
from crplace_cli.common import command
from crplace_cli.errors import CRPlaceError

ROOT = Path(__file__).resolve().parents[1]


def test_version():
    r = CliRunner().invoke(cli, ["--version"])
    assert r.exit_code == 0
    assert __version__ in r.output


def test_every_subcommand_has_help_with_example_and_common_options():
    runner = CliRunner()
    assert cli.commands, "no subcommands registered"
    for name in cli.commands:
        r = runner.invoke(cli, [name, "--help"])
        assert r.exit_code == 0, (name, r.output)
        for opt in ("--debug", "-q", "-v"):
            assert opt in r.output, (name, opt)
        assert "crplace " + name in r.output, f"`crplace {name} --help` shows no example"


def test_usage_error_exits_2():
    r = CliRunner().invoke(cli, ["no-such-command"])
    assert r.exit_code == 2


def _toy_group():
    @click.group()
    def g():
        pass

    @command(g, "fail")
    def fail():
        raise CRPlaceError("/data/x.json: not a JSON list")

    @command(g, "bug")
    def bug():
        raise RuntimeError("boom")

    return g


def test_user_error_is_one_line_exit_1_and_debug_shows_traceback():
    g = _toy_group()
    r = CliRunner().invoke(g, ["fail"])
    assert r.exit_code == 1
    lines = [l for l in r.output.splitlines() if l.strip()]
    assert lines == ["crplace: error: /data/x.json: not a JSON list"]
    r = CliRunner().invoke(g, ["fail", "--debug"])
    assert r.exit_code == 1
    assert "Traceback" in r.output


def test_unexpected_error_is_one_line_without_debug():
    r = CliRunner().invoke(_toy_group(), ["bug"])
    assert r.exit_code == 3  # internal errors have their own exit code
    assert "Traceback" not in r.output
    assert "RuntimeError: boom" in r.output and "--debug" in r.output


def _oserror_group(exc_factory):
    @click.group()
    def g():
        pass

    @command(g, "io")
    def io():
        raise exc_factory()

    return g


def test_os_errors_are_one_line_user_errors_naming_the_file(tmp_path):
    import errno
    import os

    afile = tmp_path / "afile"
    afile.write_text("")

    def makedirs_under_a_file():
        os.makedirs(afile, exist_ok=True)

    cases = [
        (lambda: FileNotFoundError(errno.ENOENT, "no such checkpoint", "run/x.pt"), "crplace: error: run/x.pt: no such checkpoint"),
        (lambda: OSError("Unable to open file\n(truncated file: eof = 5)"), "crplace: error: Unable to open file (truncated file: eof = 5)"),
        (lambda: OSError(errno.ENOSPC, "No space left on device", "/out/map.h5"), "crplace: error: /out/map.h5: No space left on device"),
    ]
    try:
        makedirs_under_a_file()
    except FileExistsError as e:
        cases.append((lambda e=e: e, f"crplace: error: {afile}: exists and is not a directory"))
    else:  # pragma: no cover
        raise AssertionError("makedirs on a file did not fail")
    for factory, want in cases:
        r = CliRunner().invoke(_oserror_group(factory), ["io"])
        assert r.exit_code == 1, r.output
        lines = [l for l in r.output.splitlines() if l.strip()]
        assert lines == [want]


def test_json_output_has_null_for_nan_and_infinity(capsys):
    """A diverged loss or an undefined metric: `NaN` is not JSON (jq refuses it); null is."""
    import json

    import numpy as np

    from crplace_cli.common import emit_json

    emit_json({"loss": float("nan"), "r": [1.0, float("inf")], "a": np.array([np.nan, 2.0]), "s": np.float32("nan"), "k": 3})
    assert json.loads(capsys.readouterr().out) == {"loss": None, "r": [1.0, None], "a": [None, 2.0], "s": None, "k": 3}


def test_check_writable_makes_the_folder_and_refuses_a_file_in_the_way(tmp_path):
    import pytest

    from crplace_cli.common import check_writable

    check_writable(tmp_path / "new" / "deeper" / "out.h5")
    assert (tmp_path / "new" / "deeper").is_dir()
    assert list((tmp_path / "new" / "deeper").iterdir()) == []  # the probe is gone
    (tmp_path / "afile").write_text("")
    with pytest.raises(CRPlaceError, match=r"afile/x/out.h5: cannot write the cache there"):
        check_writable(tmp_path / "afile" / "x" / "out.h5", "cache")
    # a file output named like a folder: refused before any work, naming the user's path
    for p in (f"{tmp_path}/rdir/", tmp_path / "new"):
        with pytest.raises(CRPlaceError, match=r"(rdir/|new): is a folder; give the results a file name"):
            check_writable(p, "results")
    check_writable(tmp_path / "new", "dataset", folder=True)   # a folder output (synth) may be one


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", readme, re.S).group(1).strip().splitlines()
    assert len(block) == 2, "Quick start must have exactly two commands: main job, tests"
    ci = (ROOT / ".ci" / "run").read_text()
    assert block[1].strip() in ci
    assert "pytest" in block[1] and "crplace demo" in block[0]


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "crplace_cli.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "crplace" in r.stdout
