"""A cached virtual environment with the official nuscenes-devkit, for tests and benchmarks.

The devkit pins numpy < 2, so it cannot share this project's environment. `devkit_python()`
creates (once) ~/.cache/crplace/devkit-venv-<key> (override the folder with CRPLACE_DEVKIT_VENV)
holding the devkit without its optional extras: only what `nuscenes.nuscenes` and
`nuscenes.utils.data_classes` import (numpy<2, pyquaternion, opencv-python-headless, matplotlib,
scikit-learn, tqdm, cachetools, Pillow). It is built under a temporary name and renamed when the
import works, so an interrupted install is never mistaken for a finished one. A failed install
(e.g. no network) raises with pip's message: callers should let it fail, not skip.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path

DEVKIT_VERSION = "1.2.0"
DEVKIT_DEPS = ("numpy<2", "pyquaternion", "opencv-python-headless", "matplotlib", "scikit-learn", "tqdm",
               "cachetools", "Pillow")
VENV_KEY = f"nuscenes-devkit-{DEVKIT_VERSION}-py{sys.version_info.major}.{sys.version_info.minor}-v1"


def venv_dir() -> Path:
    if os.environ.get("CRPLACE_DEVKIT_VENV"):
        return Path(os.environ["CRPLACE_DEVKIT_VENV"])
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "crplace" / f"devkit-venv-{VENV_KEY}"


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-15:]
        raise RuntimeError(f"devkit venv: {what} failed (exit {proc.returncode}):\n" + "\n".join(tail))


def devkit_python() -> Path:
    """Path of the python executable of the devkit venv, creating the venv if needed."""
    final = venv_dir()
    py = final / "bin" / "python"
    if py.exists():
        return py
    final.parent.mkdir(parents=True, exist_ok=True)
    with open(final.parent / f".{final.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if py.exists():
            return py
        tmp = final.with_name(final.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        base_python = getattr(sys, "_base_executable", None) or sys.executable
        _run([base_python, "-m", "venv", str(tmp)], "creating the venv")
        pip = [str(tmp / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
        _run(pip + ["--no-deps", f"nuscenes-devkit=={DEVKIT_VERSION}"], "installing nuscenes-devkit")
        _run(pip + list(DEVKIT_DEPS), "installing the devkit's dependencies")
        _run([str(tmp / "bin" / "python"), "-c",
              "from nuscenes.nuscenes import NuScenes; from nuscenes.utils.data_classes import RadarPointCloud"],
             "importing the devkit")
        # venv scripts hold absolute paths; the interpreter itself is relocatable enough for `python -c`.
        os.replace(tmp, final)
    return py
