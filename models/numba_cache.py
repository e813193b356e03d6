"""Numba's on-disk cache, keyed on the package sources: a kernel never runs code compiled from older sources.

Numba checks a cached kernel against its own file's time stamp only: after an edit to a callee in
another file (``kernels.tilt`` called by ``chain._imu``) the caller kept running the old callee, and a
module-level constant frozen into a kernel goes stale the same way. Here the cache lives in a directory
named by a hash of every ``.py`` source of the packages (models, estimation, controllers, spa), so any
edit anywhere selects a fresh directory, and ``numba.config.CACHE_DIR`` points there before any kernel is
decorated (``models/__init__.py`` and ``estimation/__init__.py`` import this module first).

The directory is the first writable one of ``$NUMBA_CACHE_DIR``, ``$XDG_CACHE_HOME`` (or ``~/.cache``)
and the temporary directory, each under ``spa-estimation/numba/<hash>``; when none is writable the
kernels compile on every start and are not cached (numba would otherwise stop at the first
``@njit(cache=True)`` with "no locator available"). A keyed directory unused for ``STALE_AFTER_S`` is
removed (by age, not by count: another checkout's process may be writing in a younger one).

Cost: hashing the ~400 kB of sources takes 1.2 ms; the price is that any edit to a source recompiles every
kernel once (a cold `spa smooth`: tens of seconds).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numba
from numba.core.dispatcher import Dispatcher

PACKAGES = ("models", "estimation", "controllers", "spa")
STALE_AFTER_S = 7 * 86400.0  # a keyed directory unused this long is removed


def source_digest(roots: Iterable[Path]) -> str:
    """SHA-256 (hex, 20 digits) of the relative paths and contents of every ``.py`` file under ``roots``."""
    digest = hashlib.sha256()
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root.parent)).encode())
            digest.update(b"\0")
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()[:20]


def base_dirs() -> list[Path]:
    """Candidate base directories, in order of preference (see the module docstring)."""
    out = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        out.append(Path(os.environ["NUMBA_CACHE_DIR"]))
    xdg = os.environ.get("XDG_CACHE_HOME")
    try:
        out.append(Path(xdg) if xdg else Path.home() / ".cache")
    except RuntimeError:  # no HOME and no password entry
        pass
    try:
        out.append(Path(tempfile.gettempdir()) / f"spa-estimation-{os.getuid() if hasattr(os, 'getuid') else 0}")
    except OSError:  # no usable temporary directory at all
        pass
    return out


def _writable_dir(path: Path) -> bool:
    """Whether ``path`` exists (created if need be) and a file can be written in it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def _prune(parent: Path, keep: Path) -> None:
    """Mark ``keep`` as used now and remove the keyed directories of ``parent`` unused for ``STALE_AFTER_S``."""
    try:
        os.utime(keep)
        now = keep.stat().st_mtime
        for old in parent.iterdir():
            if old != keep and old.is_dir() and now - old.stat().st_mtime > STALE_AFTER_S:
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return


def configure(roots: Iterable[Path], bases: Iterable[Path] | None = None) -> Path | None:
    """Point numba's cache at ``<base>/spa-estimation/numba/<hash of roots>``; None: caching turned off.

    Must run before the kernels are decorated (``@njit(cache=True)`` binds its cache directory then).
    """
    digest = source_digest(roots)
    for base in base_dirs() if bases is None else bases:
        parent = base / "spa-estimation" / "numba"
        if _writable_dir(parent / digest):
            _prune(parent, parent / digest)
            numba.config.CACHE_DIR = str(parent / digest)  # type: ignore[attr-defined]  # set from the environment
            return parent / digest
    # Nothing writable: keep every dispatcher's default NullCache (compile on each start, never fail).
    Dispatcher.enable_caching = lambda self: None  # type: ignore[method-assign]
    return None


CACHE_DIR = configure([Path(__file__).resolve().parent.parent / name for name in PACKAGES
                       if (Path(__file__).resolve().parent.parent / name).is_dir()])
