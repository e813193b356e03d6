"""A live view: the log's channels served over the Foxglove WebSocket protocol (``foxglove-sdk``) while
they are made, so that Foxglove (``ws://host:port``, subprotocol ``foxglove.websocket.v1``) shows them as
a run goes.

The view runs in a process of its own, so that nothing of it competes with the run's loop for the
interpreter: a publishing thread in the loop's process (session 5) doubled the closed loop's p99 tick by
the wall clock while the loop thread's own CPU time did not grow (the GIL and the cores it shared).

- The run's side, :class:`LiveView`: :meth:`LiveView.send` hands one batch's raw data (compact numpy
  arrays, pickled) to the view's process through a pipe and never waits for it: at most
  :data:`MAX_QUEUED` batches wait in the pipe (fewer if they do not fit its capacity), a further one is
  dropped and counted, and the count is warned once when the view closes.
- The view's process (:func:`_child`, started with ``subprocess`` in a process group of its own, so that
  a Ctrl-C in the terminal reaches the run only, which then ends the view) runs at the lowest scheduling
  priority (niceness :data:`NICENESS`, from its first statement, so every thread its imports and the SDK
  start too): a viewer must never preempt a control loop. On a machine whose cores are busy it falls
  behind, and its batches are dropped instead of the loop waiting. Not a session of its own: Linux's
  scheduler shares the CPU between sessions (autogroups) before nice values count, and a view in a session
  of its own preempted the loop (the loop's hand-off per flush took 7.4 ms by the wall clock for 1.4 ms of
  CPU time; 1.0 ms for 0.96 ms in the run's session; a loaded machine). It binds the port (a taken port
  comes back as one line, :class:`LiveError`, before the run starts), makes each batch's channels with the
  run's :class:`Build` and publishes them with :class:`LiveServer`: each message the writer's bytes for it
  (:func:`spa.io.codec.messages`, the one encoding), with the log time (arrival) as its log time.
- Stopping: :meth:`LiveView.close` (or leaving the ``with`` block) sends the stop; the view's process
  publishes what it has, waits :data:`LINGER_S` for the SDK to send it, and stops the server within
  :data:`STOP_TIMEOUT_S`; a view that does not finish within :data:`CLOSE_TIMEOUT_S` is ended. On an error
  or Ctrl-C in the run the view's process is ended at once (the kernel closes its sockets). A batch that
  cannot be published, a view that fell behind or whose process died are warnings: the run and its log
  are whole.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable
from multiprocessing.connection import Connection
from typing import Any, Protocol

from models.errors import SpaError
from models.series import Series
from spa.io.schemas import check_schema

DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket data source
# [s] between the last publish and stopping the server: foxglove-sdk 0.30 sends each client's queue from a
# task of its own, has no flush, and its stop() drops what is not sent yet (the last 0.1 s of a run was lost
# on a loaded CI machine); 0.5 s is ample for a loopback or LAN client and once per run
LINGER_S = 0.5
# [s] the longest the view waits for the server to stop: foxglove-sdk 0.30's stop() waits on every client's
# connection, and a client that no longer reads (a frozen viewer) held it for good (measured: Ctrl-C hung
# > 60 s with a test client that had stopped reading 15 s before)
STOP_TIMEOUT_S = 2.0
# batches that may wait for the view's process (0.8 s of run at spa.live.FLUSH_S): more is a view that fell
# behind, whose batches are dropped rather than shown late or the loop made to wait
MAX_QUEUED = 8
# [s] the longest the run waits, once it is done, for the view's process to take the queued batches
BACKLOG_S = 5.0
CLOSE_TIMEOUT_S = BACKLOG_S + LINGER_S + STOP_TIMEOUT_S + 1.0  # [s] then the view's process is ended
START_TIMEOUT_S = 60.0  # [s] for the view's process to import and bind its port (a loaded machine: seconds)
NICENESS = 19  # the view's process: the lowest scheduling priority
_PIPE_SIZE = 1 << 20  # [bytes] asked for the pipe to the view (Linux: /proc/sys/fs/pipe-max-size, 1 MiB)
_PAGE = 4096  # [bytes] a pipe holds whole pages: a message may start one, so each is counted a page more
# the view's process: niced first, so that its imports' threads (numpy's BLAS, ...) and the SDK's inherit it
_CHILD = (f"import json, os, sys; os.nice({NICENESS}); sys.path[:] = json.loads(sys.argv[1]); "
          "from spa.io.live import _child; _child(int(sys.argv[2]), int(sys.argv[3]))")


class LiveError(SpaError):
    """The live view cannot start (the port is taken, ...)."""


class Build(Protocol):
    """Makes the channels of one batch from the raw data the run sent (:meth:`LiveView.send`), in the view's
    process: ``start()`` once before the run (the imports its batches need), then ``build(raw)`` per batch
    -> ``topic -> Series`` of new samples of declared channels (a batch before it may have been dropped: what
    continues across batches, as the visuals' slots, comes in the raw data)."""

    def start(self) -> None: ...

    def __call__(self, raw: Any) -> dict[str, Series]: ...


class LiveServer:
    """A Foxglove WebSocket server for the channels ``(topic, schema_name)`` on ``host:port`` (port 0: a
    free one; :attr:`port` is the one bound), in the view's process (module docstring)."""

    def __init__(self, channels: dict[str, str], port: int, host: str, name: str) -> None:
        import foxglove

        from spa.io.schemas import SCHEMA_TEXTS

        self.channels = channels
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types (a port in use, ...)
            raise LiveError(f"cannot serve the live view on {host}:{port}: {' '.join(str(exc).split())}") from None
        self._foxglove = {
            topic: foxglove.Channel(topic, message_encoding="json", context=self._context,
                                    schema=foxglove.Schema(name=schema_name, encoding="jsonschema",
                                                           data=SCHEMA_TEXTS[schema_name]))
            for topic, schema_name in channels.items()}
        self.port: int = self._server.port

    def publish(self, batch: dict[str, Series]) -> None:
        """Encode and publish ``topic -> Series`` of new samples of declared channels."""
        from spa.io.codec import messages
        from spa.io.data import Channel

        unknown = sorted(set(batch) - set(self.channels))
        if unknown:
            raise ValueError(f"topics {unknown} were not declared when the live view was opened")
        for topic, series in batch.items():
            if not len(series):
                continue
            log_ns, texts = messages(Channel(topic, self.channels[topic], series))
            channel = self._foxglove[topic]
            for t_ns, text in zip(log_ns.tolist(), texts, strict=True):
                channel.log(text, log_time=t_ns)

    def stop(self) -> bool:
        """Stop the server, waiting at most STOP_TIMEOUT_S (a client that does not read holds it); whether it
        stopped in time."""
        stopper = threading.Thread(target=self._server.stop, name="spa-live-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_TIMEOUT_S)
        return not stopper.is_alive()


class LiveView:
    """The run's side of a live view (module docstring) of the channels ``(topic, schema_name)`` on
    ``host:port`` (port 0: a free one; :attr:`port` is the one bound), whose batches ``build`` makes in the
    view's process (a picklable :class:`Build`)."""

    def __init__(self, channels: Iterable[tuple[str, str]], build: Build, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", name: str = "spa") -> None:
        self.channels = dict(channels)
        for topic, schema_name in self.channels.items():
            check_schema(topic, schema_name)
        if not 0 <= port <= 65535:
            raise LiveError(f"--live-port must be in [0, 65535], got {port}")
        self.sent = 0  # batches handed to send()
        self.dropped = 0  # of them, not sent to the view because it had fallen behind
        self.served = 0  # published by the view (known once it is closed)
        self._queued: deque[int] = deque()  # [bytes] of each batch in the pipe, oldest first
        self._failed: str | None = None  # why the view stopped publishing
        self._stopped = True  # the server stopped within STOP_TIMEOUT_S
        self._done = False  # the view's process reported its end
        self._ended = False  # the view's process is gone (or the pipe to it unusable)
        down_read, down_write = os.pipe()
        up_read, up_write = os.pipe()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", _CHILD, json.dumps(sys.path), str(down_read), str(up_write)],
                pass_fds=(down_read, up_write), stdin=subprocess.DEVNULL, process_group=0)
        except BaseException:
            os.close(down_write)
            os.close(up_read)
            raise
        finally:
            os.close(down_read)
            os.close(up_write)
        self._down, self._up = Connection(down_write, readable=False), Connection(up_read, writable=False)
        self._capacity = _pipe_capacity(down_write)
        try:
            self._down.send_bytes(pickle.dumps((self.channels, port, host, name, build)))
            self.port: int = self._wait_ready(port, host)
        except BaseException:
            self._end_process()
            raise
        os.set_blocking(down_write, False)  # the accounting in send() keeps each write within the pipe's room
        self.url = f"ws://{host}:{self.port}"

    def _wait_ready(self, port: int, host: str) -> int:
        deadline = time.monotonic() + START_TIMEOUT_S
        while self._up.poll(max(0.0, deadline - time.monotonic())):
            try:
                kind, *value = self._up.recv()
            except EOFError:
                break
            if kind == "error":
                raise LiveError(value[0])
            if kind == "ready":
                return int(value[0])
        else:
            raise LiveError(f"the live view on {host}:{port} did not start within {START_TIMEOUT_S:g} s")
        raise LiveError(f"the live view's process ended before serving (exit code {self._process.wait()})")

    def send(self, raw: Any, wait_s: float = 0.0) -> None:
        """Hand one batch's raw data (picklable: compact numpy arrays) to the view's process, waiting at most
        ``wait_s`` for room (0 in the loop: never waits); a batch without room is dropped and counted."""
        self.sent += 1
        self._read()
        if self._ended:
            return
        if len(self._queued) >= MAX_QUEUED and not wait_s:  # fallen behind: not even pickled
            self.dropped += 1
            return
        deadline = time.monotonic() + wait_s
        payload = pickle.dumps(raw, protocol=pickle.HIGHEST_PROTOCOL)
        size = len(payload) + _PAGE
        while not self._room(size) and self._queued and self._read(deadline - time.monotonic()):
            pass  # only with wait_s: a reply (an ack) came
        if self._ended:
            return
        if not self._room(size):
            self.dropped += 1
            return
        try:
            self._down.send_bytes(payload)
        except OSError:  # the view's process is gone (or, against the accounting, a full pipe: the stream is cut)
            self._end_process()
            return
        self._queued.append(size)

    def _room(self, size: int) -> bool:
        """Whether a batch of ``size`` bytes (with its page) may be queued: fewer than MAX_QUEUED wait, and it
        fits the pipe with a page kept for the stop."""
        return len(self._queued) < MAX_QUEUED and sum(self._queued) + size <= self._capacity - _PAGE

    def _read(self, timeout_s: float = 0.0) -> bool:
        """Take the view's replies that came within ``timeout_s``; whether there was one."""
        got = False
        while not self._ended and self._up.poll(max(0.0, timeout_s)):
            timeout_s = 0.0
            try:
                kind, *value = self._up.recv()
            except (EOFError, OSError):
                self._end_process()
                return got
            got = True
            if kind == "ack":  # a batch has left the pipe
                self._queued.popleft()
            elif kind == "failed":
                self._failed = value[0]
            elif kind == "done":
                self.served, self._stopped = value
                self._done = True
        return got

    def close(self) -> None:
        """Stop the view (module docstring); warnings for what it could not do."""
        if not self._ended:
            try:
                self._down.send_bytes(b"")  # the stop (its page is kept free by send())
            except OSError:
                self._end_process()
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        try:
            while not self._done and not self._ended and time.monotonic() < deadline:
                self._read(deadline - time.monotonic())
            code = self._process.poll()
            finished = self._done or self._ended
        finally:  # a Ctrl-C while waiting too
            self._end_process()
        from spa.pipeline import warn

        if self._failed is not None:
            warn(f"the live view stopped publishing: {self._failed}")
        if self.dropped:
            warn(f"the live view fell behind the run: {self.dropped} of its {self.sent} batches were dropped "
                 f"(the run does not wait for it)")
        if not self._done and finished:
            warn(f"the live view's process ended during the run (exit code {code if code is not None else '?'}); "
                 f"the run went on without it")
        elif not finished:
            warn(f"the live view did not finish within {CLOSE_TIMEOUT_S:g} s of the run's end; its process was ended")
        elif not self._stopped:
            warn(f"the live view's clients did not let the server stop within {STOP_TIMEOUT_S:g} s; its process "
                 f"was ended")

    def _end_process(self) -> None:
        """End the view's process (the kernel closes its sockets) and the pipes to it."""
        self._ended = True
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait()
        for connection in (self._down, self._up):
            with contextlib.suppress(OSError):
                connection.close()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:  # an error or Ctrl-C in the run: end the view, and let that error be the one raised
            self._end_process()


def _pipe_capacity(fd: int) -> int:
    """[bytes] of the pipe ``fd`` (asking for _PIPE_SIZE where the system sets it); 64 KiB if unknown."""
    import fcntl

    with contextlib.suppress(OSError, AttributeError):
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, _PIPE_SIZE)
    try:
        return int(fcntl.fcntl(fd, fcntl.F_GETPIPE_SZ))
    except (OSError, AttributeError):
        return 1 << 16


def _child(down_fd: int, up_fd: int) -> None:
    """The view's process (module docstring): serve the batches that come on ``down_fd``, report on ``up_fd``."""
    down, up = Connection(down_fd, writable=False), Connection(up_fd, readable=False)
    channels, port, host, name, build = pickle.loads(down.recv_bytes())
    try:
        server = LiveServer(channels, port, host, name)
    except LiveError as exc:
        up.send(("error", str(exc)))
        return
    build.start()
    try:
        up.send(("ready", server.port))
        served, failed = 0, False
        while data := down.recv_bytes():  # b"": the stop
            up.send(("ack",))
            if failed:
                continue
            try:
                server.publish(build(pickle.loads(data)))
                served += 1
            except Exception as exc:  # noqa: BLE001 - reported to the run, which goes on without the view
                failed = True
                up.send(("failed", f"{type(exc).__name__}: {' '.join(str(exc).split())}"))
        time.sleep(LINGER_S)
        up.send(("done", served, server.stop()))
    except (EOFError, BrokenPipeError):  # the run is gone without a stop: nothing to finish
        pass
    os._exit(0)  # a server that did not stop would hold the interpreter's exit
