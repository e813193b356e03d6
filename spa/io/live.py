"""A live view: the log's channels served over the Foxglove WebSocket protocol (``foxglove-sdk``) while
they are made, so that Foxglove (``ws://host:port``, subprotocol ``foxglove.websocket.v1``) shows them as
a run goes.

:class:`LiveServer` declares each channel with the schema text a log embeds (``jsonschema``, JSON
messages) and publishes batches of samples as the log would hold them: each message is the writer's
bytes for it (:func:`spa.io.codec.messages`, the one encoding), with the log time (arrival) as the
message's log time. :meth:`LiveServer.add` only queues a batch; a background thread encodes and
publishes it, so the caller's loop does not wait for either (the encoding kernel runs without the GIL).
The server is always stopped: by :meth:`LiveServer.close` or on leaving the ``with`` block, on an error
or Ctrl-C too.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable

from models.errors import SpaError
from models.series import Series
from spa.io.codec import messages
from spa.io.data import Channel
from spa.io.schemas import SCHEMA_TEXTS, check_schema

DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket data source
# [s] between the last publish and stopping the server: foxglove-sdk 0.30 sends each client's queue from a
# task of its own, has no flush, and its stop() drops what is not sent yet (the last 0.1 s of a run was lost
# on a loaded CI machine); 0.5 s is ample for a loopback or LAN client and once per run
LINGER_S = 0.5
# [s] the longest a run waits for the server to stop: foxglove-sdk 0.30's stop() waits on every client's
# connection, and a client that no longer reads (a frozen viewer) held it for good (measured: Ctrl-C hung
# > 60 s with a test client that had stopped reading 15 s before)
STOP_TIMEOUT_S = 2.0
_STOP = None


class LiveError(SpaError):
    """The live view cannot start (the port is taken, ...)."""


class LiveServer:
    """A Foxglove WebSocket server for the channels ``(topic, schema_name)`` (module docstring) on
    ``host:port`` (port 0: a free one; :attr:`port` is the one bound)."""

    def __init__(self, channels: Iterable[tuple[str, str]], port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 name: str = "spa") -> None:
        import foxglove

        self.channels = dict(channels)
        for topic, schema_name in self.channels.items():
            check_schema(topic, schema_name)
        if not 0 <= port <= 65535:
            raise LiveError(f"--live-port must be in [0, 65535], got {port}")
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types (a port in use, ...)
            raise LiveError(f"cannot serve the live view on {host}:{port}: {' '.join(str(exc).split())}") from None
        self._foxglove = {
            topic: foxglove.Channel(topic, message_encoding="json", context=self._context,
                                    schema=foxglove.Schema(name=schema_name, encoding="jsonschema",
                                                           data=SCHEMA_TEXTS[schema_name]))
            for topic, schema_name in self.channels.items()}
        self.port: int = self._server.port
        self.url = f"ws://{host}:{self.port}"
        self.published = 0  # messages handed to the server
        self._error: BaseException | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="spa-live", daemon=True)
        self._thread.start()

    def add(self, batch: dict[str, Series] | Callable[[], dict[str, Series]]) -> None:
        """Queue ``topic -> Series`` of new samples of declared channels, or a function that makes them
        (called by the background thread, which then publishes them)."""
        self._queue.put(batch)

    def _drain(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            if self._error is not None:
                continue
            try:
                batch = item() if callable(item) else item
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
                    self.published += len(texts)
            except Exception as exc:  # noqa: BLE001 - reported by close(), the run goes on without the view
                self._error = exc

    def close(self) -> None:
        """Publish what is queued, then stop the server; a warning if a batch could not be published."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()
            time.sleep(LINGER_S)
        if self._stop():  # a server still stopping in the background keeps its channels
            for channel in self._foxglove.values():
                channel.close()
        if self._error is not None:  # a warning: the run itself is whole, and is written after this
            error, self._error = self._error, None
            from spa.pipeline import warn

            warn(f"the live view stopped publishing: {type(error).__name__}: {error}")

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
            return
        try:  # an error or Ctrl-C in the run: stop the server, and let that error be the one raised
            self._queue.put(_STOP)
            self._stop()
        except Exception:  # noqa: BLE001, S110
            pass

    def _stop(self) -> bool:
        """Stop the server, waiting at most STOP_TIMEOUT_S (a client that does not read is left behind);
        whether it stopped in time."""
        stopper = threading.Thread(target=self._server.stop, name="spa-live-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_TIMEOUT_S)
        if stopper.is_alive():
            from spa.pipeline import warn

            warn(f"the live view's clients did not let the server stop within {STOP_TIMEOUT_S:g} s; left behind")
            return False
        return True
