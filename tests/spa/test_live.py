"""``--live``: a Foxglove WebSocket client (RFC 6455 framing by hand, no client package needed; the subprotocol
``foxglove.sdk.v1`` that foxglove-sdk 0.30 speaks, offered beside the older ``foxglove.websocket.v1``) connects to
``spa control --live`` and ``spa smooth --method fixed-lag --live``, subscribes to every channel and receives the
scene, the estimate and the sensors, each message the log's; the server is gone when the run ends, on Ctrl-C too;
a taken port is a one-line error. The view's process (spa/io/live.py): its taken port reaches the run as one line,
a view that falls behind has its batches dropped and never blocks the run, a view that dies is a warning and the
log is whole."""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from spa.io.schemas import SCHEMA_TEXTS
from tests.spa.cli_helpers import spa

ROOT = Path(__file__).resolve().parents[2]
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol v1, just enough to subscribe and read."""

    def __init__(self, port: int, timeout_s: float = 60.0, receive_buffer: int | None = None):
        self.sock = socket.socket()
        if receive_buffer is not None:  # before connecting: the window the server may fill
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
        self.sock.settimeout(timeout_s)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
        response = b""
        while b"\r\n\r\n" not in response:
            response += self.sock.recv(1)
        assert response.startswith(b"HTTP/1.1 101"), response
        chosen = re.search(rb"sec-websocket-protocol: *([^\r]+)", response, re.IGNORECASE)
        assert chosen and chosen.group(1).decode() in SUBPROTOCOLS, response

    def _exact(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            part = self.sock.recv(n - len(out))
            if not part:
                raise EOFError
            out += part
        return out

    def frame(self) -> tuple[int, bytes]:
        """The next data frame (opcode 1 text, 2 binary); EOFError once the server has closed."""
        while True:
            first, second = self._exact(2)
            length = second & 0x7F
            if length == 126:
                length = struct.unpack(">H", self._exact(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", self._exact(8))[0]
            payload = self._exact(length)
            opcode = first & 0x0F
            if opcode == 8:
                raise EOFError
            if opcode in (1, 2):
                assert first & 0x80, "fragmented frames are not expected from the server"
                return opcode, payload

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        head = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126
                                else bytes([0x80 | 126]) + struct.pack(">H", len(data)))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def subscribe_all(self, wanted: set[str]) -> dict[int, dict]:
        """Read until every ``wanted`` topic is advertised; subscribe to all advertised channels (subscription
        id = channel id); the advertised channels by id."""
        channels: dict[int, dict] = {}
        while not wanted <= {c["topic"] for c in channels.values()}:
            opcode, payload = self.frame()
            if opcode == 1 and json.loads(payload)["op"] == "advertise":
                channels |= {c["id"]: c for c in json.loads(payload)["channels"]}
        self.send_text(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in channels]}))
        return channels

    def messages(self, channels: dict[int, dict]) -> dict[str, list[tuple[int, bytes]]]:
        """(log time [ns], payload) per topic until the server closes."""
        out: dict[str, list[tuple[int, bytes]]] = {}
        try:
            while True:
                opcode, payload = self.frame()
                if opcode == 2 and payload[0] == 1:  # message data: subscription id, log time, message
                    subscription, log_ns = struct.unpack_from("<IQ", payload, 1)
                    out.setdefault(channels[subscription]["topic"], []).append((log_ns, payload[13:]))
        except (EOFError, ConnectionError):
            pass
        return out


def _start(*args) -> tuple[subprocess.Popen, int]:
    """``spa ARGS`` in the background; its live view's port from the line it prints."""
    proc = subprocess.Popen([sys.executable, "-m", "spa", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    for line in proc.stderr:
        match = re.search(r"live view at ws://127\.0\.0\.1:(\d+)", line)
        if match:
            return proc, int(match.group(1))
    proc.wait()
    pytest.fail(f"no live view announced (exit {proc.returncode})")


def _log_messages(path: Path, topic: str) -> dict[int, bytes]:
    with open(path, "rb") as fh:
        return {m.log_time: m.data for _, c, m in make_reader(fh).iter_messages(topics=[topic])}


def _served(args, wanted: set[str]) -> tuple[subprocess.CompletedProcess, dict, dict]:
    proc, port = _start(*args)
    try:
        client = FoxgloveClient(port)
        channels = client.subscribe_all(wanted)
        received = client.messages(channels)
        out, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
        proc.wait()
    return subprocess.CompletedProcess(args, proc.returncode, out, err), channels, received


def _numbers(message) -> list[float]:
    if isinstance(message, dict):
        return [v for value in message.values() for v in _numbers(value)]
    if isinstance(message, list):
        return [v for value in message for v in _numbers(value)]
    return [message] if isinstance(message, (int, float)) else []


def _check_same_as_log(log: Path, received: dict, topics: set[str]) -> None:
    """Each message served is the log's at the same log time: the same bytes, but for the quantities an estimate
    derives from its state (phi, theta, tip, marker, the marker covariance, the visuals), computed per batch live
    and over the whole run for the log, where numpy's vector loops may round the last bit otherwise (1e-12)."""
    for topic in topics:
        logged = _log_messages(log, topic)
        got = received[topic]
        assert got, topic
        for t, data in got:
            if data == logged[t]:
                continue
            assert topic.startswith(("/estimate/", "/visual/estimate/")), topic
            live, written = json.loads(data), json.loads(logged[t])
            state = ("timestamp", "pressure_pa", "length_m", "length_rate_m_s", "covariance", "status")
            assert [live.get(k) for k in state] == [written.get(k) for k in state], topic
            assert np.allclose(_numbers(live), _numbers(written), rtol=1e-12, atol=1e-15), topic


def test_control_live_serves_the_loop_as_the_log_holds_it(tmp_path):
    out = tmp_path / "circle.mcap"
    scene = {"/visual/actuator", "/visual/estimate/fixed-lag"}
    estimate = {"/estimate/fixed-lag/state", "/estimate/fixed-lag/tf"}
    sensors = {"/bench/pressure", "/imu/orientation", "/camera/marker", "/bench/valve_command"}
    result, channels, received = _served(("control", "circle-T5", "--feedback", "fixed-lag", "--duration", 3,
                                          "--tick-cost", 0.001, "--seed", 1, "--live-port", 0, "-o", out),
                                         scene | estimate | sensors)
    assert result.returncode == 0, result.stderr
    advertised = {c["topic"]: c for c in channels.values()}
    for topic in scene | estimate | sensors:
        c = advertised[topic]
        assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema")
        assert c["schema"].encode() == SCHEMA_TEXTS[c["schemaName"]], topic
    assert scene | estimate | sensors <= set(received)
    # The same bytes as the log's messages at the same log times (the sensors and the feedback estimate).
    _check_same_as_log(out, received, sensors | {"/estimate/fixed-lag/state"})
    state = json.loads(received["/estimate/fixed-lag/state"][-1][1])
    assert {"pressure_pa", "length_m", "covariance", "marker_position_m", "status"} <= set(state)
    frame = json.loads(received["/estimate/fixed-lag/tf"][-1][1])
    assert (frame["parent_frame_id"], frame["child_frame_id"]) == ("base", "fixed-lag/tip")
    # The run's whole span is served: the last estimate is at the end of the loop.
    assert received["/estimate/fixed-lag/state"][-1][0] > 2.9e9


def test_smooth_live_serves_the_fixed_lag_replay(run_log, tmp_path):
    out = tmp_path / "est.mcap"
    wanted = {"/estimate/fixed-lag/state", "/visual/estimate/fixed-lag", "/estimate/fixed-lag/tf", "/bench/pressure",
              "/visual/actuator", "/tf"}
    result, _, received = _served(("smooth", run_log, "--method", "fixed-lag", "--live-port", 0, "-o", out), wanted)
    assert result.returncode == 0, result.stderr
    assert wanted <= set(received)
    _check_same_as_log(out, received, {"/estimate/fixed-lag/state", "/visual/estimate/fixed-lag", "/bench/pressure"})
    # With its uncertainty: the replay's covariance is served (the loop's feedback has none online).
    cov = json.loads(received["/estimate/fixed-lag/state"][-1][1])["covariance"]
    assert len(cov) == 81 and all(c is not None for c in cov) and cov[0] > 0
    # The input messages from the subscription on, each once, in the log's order, up to the log's last.
    served = [t for t, _ in received["/bench/pressure"]]
    assert served == sorted(set(served)) and served[-1] == max(_log_messages(run_log, "/bench/pressure"))


def test_ctrl_c_stops_the_server(tmp_path):
    proc, port = _start("control", "circle-T5", "--feedback", "fixed-lag", "--duration", 60, "--live-port", 0,
                        "-o", tmp_path / "long.mcap")
    try:
        client = FoxgloveClient(port)
        client.subscribe_all({"/estimate/fixed-lag/state"})
        client.frame()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5)
    assert not (tmp_path / "long.mcap").exists()


def test_ctrl_c_with_a_client_that_stopped_reading(tmp_path):
    """A viewer that no longer reads (frozen) fills its connection; the run still stops on Ctrl-C (the
    server's stop is waited for at most STOP_TIMEOUT_S, and the client left behind)."""
    proc, port = _start("control", "circle-T5", "--feedback", "fixed-lag", "--duration", 60, "--live-port", 0,
                        "-o", tmp_path / "long.mcap")
    try:
        client = FoxgloveClient(port, receive_buffer=4096)
        client.subscribe_all({"/estimate/fixed-lag/state"})
        client.frame()
        time.sleep(8.0)  # not reading: the server's send buffer for this client fills
        proc.send_signal(signal.SIGINT)
        interrupted = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took_s = time.monotonic() - interrupted
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, err
    assert took_s < 15.0  # STOP_TIMEOUT_S and the exit (without it: ~30 s measured, or for good)
    assert "Traceback" not in err
    assert not (tmp_path / "long.mcap").exists()


def test_a_taken_port_is_a_one_line_error(run_log, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for args in (("control", "circle-T5", "--feedback", "truth", "--duration", 1, "-o", tmp_path / "c.mcap"),
                     ("smooth", run_log, "--method", "fixed-lag", "-o", tmp_path / "s.mcap")):
            result = spa(*args, "--live-port", port)
            assert result.returncode == 2, result.stderr
            assert result.stderr.strip().splitlines()[-1].startswith(f"spa: error: cannot serve the live view on "
                                                                     f"127.0.0.1:{port}")
            assert "Traceback" not in result.stderr
    result = spa("smooth", run_log, "--method", "batch", "--live", "-o", tmp_path / "b.mcap")
    assert result.returncode == 2 and "--live serves the fixed-lag replay" in result.stderr
    assert not any(tmp_path.iterdir())


def _pressure(t0: float, n: int = 10):
    from models.series import Series

    t = t0 + np.arange(n) * 1e-3
    return {"/bench/pressure": Series(t, t + 1e-4, {"chamber_pa": np.full((n, 3), 1e5), "supply_pa": np.full(n, 3e5),
                                                   "atmosphere_pa": np.full(n, 1e5)})}


def _view_processes() -> list[int]:
    """This process' children that are a live view's process (Linux /proc)."""
    children = [int(pid) for task in Path("/proc/self/task").iterdir()
                for pid in (task / "children").read_text().split()]
    return [pid for pid in children if b"spa.io.live" in Path(f"/proc/{pid}/cmdline").read_bytes()]


def test_the_view_process_reports_a_taken_port_as_one_line():
    from spa.io.live import LiveError, LiveView
    from tests.spa.live_builds import Passthrough

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(LiveError) as error:
            LiveView([("/bench/pressure", "spa.Pressure")], Passthrough(), port=port)
    message = str(error.value)
    assert message.startswith(f"cannot serve the live view on 127.0.0.1:{port}: ") and "\n" not in message
    assert not _view_processes()  # the view's process is gone with it


def test_a_view_that_falls_behind_drops_batches_and_never_blocks_the_run():
    """A view's process that takes 0.2 s per batch: the run's sends return at once, the batches beyond the
    queue are dropped (counted, one warning), the queued ones are all served."""
    from spa.io.live import MAX_QUEUED, NICENESS, LiveView
    from spa.pipeline import SpaWarning
    from tests.spa.live_builds import Stalled

    view = LiveView([("/bench/pressure", "spa.Pressure")], Stalled(0.2), port=0)
    assert os.getpriority(os.PRIO_PROCESS, view._process.pid) == NICENESS  # a viewer never preempts the loop
    took = []
    for i in range(40):
        start = time.perf_counter()
        view.send(_pressure(i * 0.01))
        took.append(time.perf_counter() - start)
    assert max(took) < 0.1  # never waits for the view (0.2 s per batch: one wait is 0.2 s)
    assert MAX_QUEUED <= view.sent - view.dropped <= MAX_QUEUED + 3 and view.sent == 40
    with pytest.warns(SpaWarning, match=f"the live view fell behind the run: {view.dropped} of its 40 batches were "
                                        "dropped") as caught:
        view.close()
    assert len(caught) == 1
    assert view.served == view.sent - view.dropped  # what was queued was served


def test_a_batch_that_cannot_be_published_is_a_warning_not_a_lost_run():
    """The run is written after the view closes: a publishing failure must not raise there."""
    from spa.io.live import LiveView
    from spa.pipeline import SpaWarning
    from tests.spa.live_builds import Passthrough

    view = LiveView([("/bench/pressure", "spa.Pressure")], Passthrough(), port=0)
    view.send({"/not/declared": _pressure(0.0)["/bench/pressure"]})
    with pytest.warns(SpaWarning, match="the live view stopped publishing: ValueError: topics"):
        view.close()


def test_the_view_process_dying_mid_run_is_a_warning_and_the_log_is_whole(tmp_path, monkeypatch):
    import signal as signals

    from spa import live, pipeline

    def counts(path: Path) -> dict[str, int]:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics is not None
        return {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}

    views: list = []

    class Recorded(live.LiveView):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            views.append(self)

    def kill_the_view(stage: str, done: float) -> None:
        if done >= 0.4 and views and views[0]._process.poll() is None:
            os.kill(views[0]._process.pid, signals.SIGKILL)

    monkeypatch.setattr(live, "LiveView", Recorded)
    run = ("circle-T5", "fixed-lag")
    options = {"seed": 1, "duration_s": 2.0, "tick_cost_s": 0.001}
    with pytest.warns(pipeline.SpaWarning, match=r"the live view's process ended during the run \(exit code -9\); "
                                                 "the run went on without it"):
        served = pipeline.control(*run, tmp_path / "live.mcap", live_port=0, progress=kill_the_view, **options)
    plain = pipeline.control(*run, tmp_path / "plain.mcap", **options)
    assert served.messages == plain.messages
    assert counts(tmp_path / "live.mcap") == counts(tmp_path / "plain.mcap")
