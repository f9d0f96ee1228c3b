"""Small file helpers shared by the nuScenes readers and writers."""
from __future__ import annotations

import os
from pathlib import Path

from crplace_cli.errors import CRPlaceError


def read_bytes(path) -> bytes:
    """Whole file as bytes; a missing/unreadable file is a one-line CRPlaceError naming it."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise CRPlaceError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise CRPlaceError(f"{path}: is a directory, expected a file") from None
    except OSError as e:
        raise CRPlaceError(f"{path}: cannot read ({e.strerror})") from None


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write `data` to a temporary name beside `path`, then rename: no half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def replace_dir(tmp, final) -> Path:
    """Move the finished folder `tmp` to `final`, replacing an existing `final`.

    The old folder is renamed aside first and deleted only after the new one is in place, so at
    every moment `final` is either the old complete folder or the new complete one."""
    import shutil

    tmp, final = Path(tmp), Path(final)
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old)
    else:
        os.replace(tmp, final)
    return final
