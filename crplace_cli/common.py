"""CLI conventions shared by every subcommand.

- `command(group, name)` adds `-v/-q/--debug` and turns user errors into one line on stderr and
  exit 1 (click's usage errors keep exit 2, internal errors exit 3); `--debug` shows the traceback.
- `progress(total, desc)`: a rich progress bar on stderr, silent when stderr is not a terminal or
  with `-q`.
- `info/warn/debug`: logs on stderr; `emit_json`: data on stdout.
"""
from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import sys
import traceback

import click
from rich.console import Console

from .errors import CRPlaceError

_DEFAULT_STATE = {"verbosity": 0, "debug": False}
INTERNAL_ERROR_EXIT = 3  # a bug in crplace, not the user's input (that is exit 1; usage errors 2)


def _state() -> dict:
    """Verbosity/debug of the current invocation (kept in click's context meta, so each
    invocation starts fresh; outside click, the defaults)."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return dict(_DEFAULT_STATE)
    return ctx.meta.setdefault("crplace.state", dict(_DEFAULT_STATE))
_stderr = Console(stderr=True, highlight=False, soft_wrap=True)


def stderr_console() -> Console:
    return _stderr


def user_error_types() -> tuple:
    """Exception types that are the user's to fix (one line, exit 1)."""
    # Any OSError (missing file, permissions, full disk, a file where a folder is expected, an
    # unreadable HDF5) is about the user's files or machine, not a bug in crplace.
    types = [CRPlaceError, OSError]
    try:
        from db import DBError

        types.append(DBError)
    except ImportError:  # pragma: no cover - during bootstrap
        pass
    try:
        from models.errors import ModelError

        types.append(ModelError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(types)


def user_error_message(e: BaseException) -> str:
    """One line for a user error: `FILE: problem` for OSErrors (no `[Errno N]`, no repr quotes)."""
    if isinstance(e, OSError) and e.filename is not None:
        name = os.fspath(e.filename)
        why = e.strerror or str(e)
        if isinstance(e, FileExistsError) and os.path.exists(name) and not os.path.isdir(name):
            why = "exists and is not a directory"
        return f"{name}: {why}" + (f" -> {os.fspath(e.filename2)}" if e.filename2 is not None else "")
    msg = str(e)
    if isinstance(e, OSError):
        msg = re.sub(r"^\[Errno -?\d+\]\s*", "", msg)
    return " ".join(msg.split()) or type(e).__name__


def check_writable(path, what: str = "output", folder: bool = False) -> None:
    """Fail before any work when `path` cannot be written: make its folder if missing and try a
    file there, so that a typo or a read-only disk is not found only after hours of encoding.
    A file output (`folder` False) named like a folder (a trailing slash, an existing directory)
    is refused: the error would otherwise come at the end and name a temporary file."""
    import tempfile

    p = os.fspath(path)
    if not folder and (p.endswith(("/", os.sep)) or os.path.isdir(p)):
        raise CRPlaceError(f"{p}: is a folder; give the {what} a file name")
    parent = os.path.dirname(os.path.abspath(p))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as e:
        raise CRPlaceError(f"{os.fspath(path)}: cannot write the {what} there ({user_error_message(e)})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".crplace-probe-", dir=parent)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise CRPlaceError(f"{os.fspath(path)}: cannot write the {what} in {parent} ({e.strerror or e})") from None


def info(msg: str) -> None:
    if _state()["verbosity"] >= 0:
        _stderr.print(msg, markup=False)


def warn(msg: str) -> None:
    if _state()["verbosity"] >= -1:
        _stderr.print(f"warning: {msg}", markup=False, style="yellow")


def debug(msg: str) -> None:
    if _state()["verbosity"] >= 1:
        _stderr.print(msg, markup=False, style="dim")


def emit_json(obj) -> None:
    """Write one JSON document (or one JSON line) to stdout."""
    sys.stdout.write(json.dumps(_finite(obj), default=_json_default, allow_nan=False) + "\n")
    sys.stdout.flush()


def _finite(o):
    """`o` with every NaN / infinity (floats, numpy scalars and arrays) as None: JSON has no NaN,
    and jq or a strict parser refuses Python's `NaN` token (a diverged loss, an undefined metric)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        return o
    if isinstance(o, np.ndarray):
        return _finite(o.tolist())
    if isinstance(o, np.floating):
        return _finite(float(o))
    return o


def _json_default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class _NullProgress:
    def advance(self, n: int = 1) -> None:
        pass

    def update(self, **kw) -> None:
        pass


class _RichProgress:
    def __init__(self, progress, task):
        self._p, self._t = progress, task

    def advance(self, n: int = 1) -> None:
        self._p.advance(self._t, n)

    def update(self, **kw) -> None:
        self._p.update(self._t, **kw)


def progress_enabled() -> bool:
    return _state()["verbosity"] >= 0 and _stderr.is_terminal


@contextlib.contextmanager
def progress(total: int | None, desc: str):
    """Progress bar on stderr; yields an object with `advance(n)` and `update(description=...)`."""
    if not progress_enabled():
        yield _NullProgress()
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    cols = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*cols, console=_stderr, transient=False) as p:
        yield _RichProgress(p, p.add_task(desc, total=total))


def _set_verbosity(ctx, param, value):
    st = _state()
    if value:
        if param.name == "verbose":
            st["verbosity"] = max(st["verbosity"], 0) + value
        elif param.name == "quiet":
            st["verbosity"] = -value
        elif param.name == "debug":
            st["debug"] = True
    return value


def common_options(f):
    """-v/-q/--debug, usable on the group and on every subcommand."""
    f = click.option("-v", "--verbose", count=True, expose_value=False, callback=_set_verbosity, is_eager=True, help="More log output on stderr (repeatable).")(f)
    f = click.option("-q", "--quiet", count=True, expose_value=False, callback=_set_verbosity, is_eager=True, help="Less output on stderr: no progress bars, warnings only (-qq: errors only).")(f)
    f = click.option("--debug", is_flag=True, expose_value=False, callback=_set_verbosity, is_eager=True, help="Show full tracebacks on errors.")(f)
    return f


def handle_errors(f):
    """Run a command; user errors become `crplace: error: ...` on stderr and exit 1, bugs exit 3."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        try:
            return f(*args, **kwargs)
        except (click.exceptions.Exit, click.ClickException, click.exceptions.Abort):
            raise
        except KeyboardInterrupt:
            _stderr.print("crplace: interrupted", markup=False)
            sys.exit(130)
        except BrokenPipeError:  # `crplace query ... | head`
            try:
                sys.stdout = open(os.devnull, "w")
            finally:
                sys.exit(0)
        except user_error_types() as e:
            if _state()["debug"]:
                traceback.print_exc()
            msg = user_error_message(e)
            _stderr.print(f"crplace: error: {msg}", markup=False, style="red")
            sys.exit(1)
        except Exception as e:  # a bug: still one line unless --debug
            if _state()["debug"]:
                traceback.print_exc()
            else:
                _stderr.print(f"crplace: internal error: {type(e).__name__}: {' '.join(str(e).split())} (rerun with --debug for the traceback)", markup=False, style="red")
            sys.exit(INTERNAL_ERROR_EXIT)

    return wrapper


def command(group: click.Group, name: str, **kwargs):
    """Register a subcommand on `group` with the common options and error handling."""

    def deco(f):
        return group.command(name, **kwargs)(common_options(handle_errors(f)))

    return deco
