"""models/numba_cache.py: a kernel never runs code compiled from older sources; no writable cache dir is fine."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from models import numba_cache

ROOT = Path(__file__).resolve().parents[2]

CALLER = """
from numba import njit
import callee

@njit(cache=True)
def g(x):
    return 2.0 * callee.f(x)
"""
CALLEE = """
from numba import njit

@njit(cache=True)
def f(x):
    return x + {offset}
"""


def _run(code: str, env: dict | None = None, cwd: Path = ROOT) -> str:
    """Run ``code`` in a fresh interpreter from the project root; its stdout (a failure shows stderr)."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_an_edited_callee_in_another_module_is_recompiled(tmp_path):
    """Numba alone keeps running the old callee here (its index checks only the caller's own file)."""
    pkg, cache = tmp_path / "pkg", tmp_path / "cache"
    pkg.mkdir()
    (pkg / "caller.py").write_text(CALLER)
    code = f"""
        import sys
        from pathlib import Path
        from models import numba_cache
        print(numba_cache.configure([Path({str(pkg)!r})], bases=[Path({str(cache)!r})]))
        sys.path.insert(0, {str(pkg)!r})
        import caller
        print(caller.g(1.0))
    """
    (pkg / "callee.py").write_text(CALLEE.format(offset=1.0))
    first_dir, first = _run(code).splitlines()
    assert float(first) == 4.0
    assert list(Path(first_dir).rglob("*.nbi")), "nothing was cached"
    assert _run(code).splitlines() == [first_dir, first]  # unchanged sources: the same directory

    (pkg / "callee.py").write_text(CALLEE.format(offset=10.0))
    second_dir, second = _run(code).splitlines()
    assert float(second) == 22.0
    assert second_dir != first_dir


def test_the_digest_sees_every_source_edit(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "m.py").write_text("X = 1\n")
    before = numba_cache.source_digest([tmp_path / "a"])
    (tmp_path / "a" / "m.py").write_text("X = 2\n")
    assert numba_cache.source_digest([tmp_path / "a"]) != before


def _unwritable(tmp_path: Path) -> Path:
    """A path no one can create anything under (a regular file's child: holds even for root)."""
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    return blocker / "home"


def test_nothing_writable_turns_caching_off_and_still_runs(tmp_path):
    out = _run(f"""
        from pathlib import Path
        from numba import njit
        from models import numba_cache
        print(numba_cache.configure([Path("models")], bases=[Path({str(_unwritable(tmp_path))!r})]))

        @njit(cache=True)
        def h(x):
            return 3.0 * x

        print(h(2.0))
    """)
    assert out.splitlines() == ["None", "6.0"]


@pytest.mark.slow
def test_spa_runs_without_a_writable_home_or_cache_dir(tmp_path):
    """Issue 9: HOME and XDG_CACHE_HOME unwritable, NUMBA_CACHE_DIR unset: the temporary directory serves."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env |= {"HOME": str(_unwritable(tmp_path)), "XDG_CACHE_HOME": str(_unwritable(tmp_path) / "cache"),
            "MPLCONFIGDIR": str(tmp_path / "mpl")}
    cache_dir = _run("from models import numba_cache; print(numba_cache.CACHE_DIR)", env=env)
    assert Path(cache_dir).is_relative_to(Path(tempfile.gettempdir()))
    log = tmp_path / "run.mcap"
    done = subprocess.run([sys.executable, "-m", "spa", "simulate", "validation-sine", "--duration", "0.5",
                           "--seed", "1", "-o", str(log)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    assert log.stat().st_size > 0
