"""Writes that cannot lose or mix data (issue 9): a unique temporary file renamed atomically, removed
on SIGTERM and SIGHUP; two writers of the same path leave one whole log from one of them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from models.series import Series
from spa import io

ROOT = Path(__file__).resolve().parents[3]

_WRITER = """
import sys
import numpy as np
from models.series import Series
from spa import io
n, value = int(sys.argv[2]), float(sys.argv[3])
t = np.arange(n) / 1000.0
pressure = Series(t, t, {"chamber_pa": np.full((n, 3), value), "supply_pa": np.full(n, value),
                         "atmosphere_pa": np.full(n, value)})
print("writing", flush=True)
io.write_log(sys.argv[1], [io.Channel("/bench/pressure", "spa.Pressure", pressure)])
"""


def _writer(path, samples: int, value: float) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(samples), str(value)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _pressure(n: int = 5) -> Series:
    t = np.arange(n) / 1000.0
    return Series(t, t, {"chamber_pa": np.ones((n, 3)), "supply_pa": np.ones(n), "atmosphere_pa": np.ones(n)})


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_during_a_write_removes_the_temporary_file(tmp_path, signum):
    out = tmp_path / "big.mcap"
    process = _writer(out, 2_000_000, 1.5)
    assert process.stdout.readline() == "writing\n"
    deadline = time.monotonic() + 60
    while not any(name.endswith(".partial") for name in os.listdir(tmp_path)):
        assert time.monotonic() < deadline and process.poll() is None, process.stderr.read()
        time.sleep(0.005)
    process.send_signal(signum)
    if signal.getsignal(signum) == signal.SIG_IGN:  # inherited ignored (nohup): the write goes on, whole
        assert process.wait(timeout=120) == 0, process.stderr.read()
        assert os.listdir(tmp_path) == ["big.mcap"] and io.read_log(out).damage is None
        return
    assert process.wait(timeout=60) == -signum  # the signal still ends the process as it would have
    assert os.listdir(tmp_path) == []


def test_two_writers_of_one_path_leave_one_whole_log_from_one_of_them(tmp_path):
    out = tmp_path / "shared.mcap"
    for trial in range(2):
        writers = [_writer(out, 200_000, 1.0), _writer(out, 150_000, 2.0)]
        assert [w.wait(timeout=120) for w in writers] == [0, 0], [w.stderr.read() for w in writers]
        log = io.read_log(out)
        assert log.damage is None
        pressure = log.channels["/bench/pressure"]
        value = pressure.fields["supply_pa"][0]
        assert (value, len(pressure)) in ((1.0, 200_000), (2.0, 150_000)), trial
        assert np.all(pressure.fields["chamber_pa"] == value)
        assert os.listdir(tmp_path) == ["shared.mcap"]


def test_the_log_gets_the_permissions_open_would_give(tmp_path):
    umask = os.umask(0o022)
    try:
        io.write_log(tmp_path / "a.mcap", [io.Channel("/bench/pressure", "spa.Pressure", _pressure())])
    finally:
        os.umask(umask)
    assert (tmp_path / "a.mcap").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_leaves_the_previous_log_and_no_temporary_file(tmp_path):
    path = tmp_path / "run.mcap"
    io.write_log(path, [io.Channel("/bench/pressure", "spa.Pressure", _pressure())])
    before = path.read_bytes()

    def fail(done):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.write_log(path, [io.Channel("/bench/pressure", "spa.Pressure", _pressure(50))], progress=fail)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["run.mcap"]
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handlers are restored
