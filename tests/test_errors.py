"""Exit codes: 1 for the user's input (one line), 3 for a bug in crplace (one line unless --debug)."""
import click
from click.testing import CliRunner

from crplace_cli.common import command
from crplace_cli.errors import CRPlaceError


def _group():
    @click.group()
    def g():
        pass

    @command(g, "bug")
    def bug():
        return {}["missing"]

    @command(g, "user")
    def user():
        raise CRPlaceError("x.h5: bad")

    return g


def test_internal_errors_exit_3_user_errors_exit_1():
    g = _group()
    r = CliRunner().invoke(g, ["bug"])
    assert r.exit_code == 3 and r.stderr.startswith("crplace: internal error: KeyError") and "Traceback" not in r.stderr
    r = CliRunner().invoke(g, ["bug", "--debug"])
    assert r.exit_code == 3 and "Traceback" in r.stderr
    r = CliRunner().invoke(g, ["user"])
    assert r.exit_code == 1 and r.stderr == "crplace: error: x.h5: bad\n"
