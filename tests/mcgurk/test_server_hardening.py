"""The experiment server under abuse (issue 18 items 3, 6 and 9), over real sockets on 127.0.0.1."""

from __future__ import annotations

import argparse
import csv
import io
import json
import socket
import sqlite3
import threading
import time

import pytest

from hierface.commands import mcgurk_cmd
from hierface.errors import HierfaceError
from hierface.mcgurk import server as server_mod
from hierface.mcgurk.server import make_server, new_participant_id

from . import make_fake_stimdir

TOKEN = "hardening-admin-token"


@pytest.fixture(scope="module")
def stimdir(tmp_path_factory):
    return make_fake_stimdir(tmp_path_factory.mktemp("stim") / "stim", sizes=((32, 24),), duration_s=0.2)[0]


@pytest.fixture()
def server(stimdir, tmp_path):
    srv = make_server(stimdir, tmp_path / "exp.sqlite", port=0, admin_token=TOKEN, request_timeout=1.0)
    th = srv.start_thread()
    yield srv
    srv.shutdown()
    srv.server_close()
    th.join(5)


def _connect(srv) -> socket.socket:
    return socket.create_connection(srv.server_address, timeout=10)


def _read_all(sock: socket.socket, *, until: float = 10.0) -> bytes:
    """Everything the server sends until it closes the connection (or ``until`` seconds pass)."""
    sock.settimeout(until)
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except TimeoutError:
        pass
    return out


def _n_participants(srv) -> int:
    return sqlite3.connect(srv.store.path).execute("SELECT COUNT(*) FROM participants").fetchone()[0]


def test_idle_and_half_sent_connections_are_closed(server):
    idle = [_connect(server) for _ in range(20)]
    half = [_connect(server) for _ in range(20)]
    for s in half:
        s.sendall(b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Type: appl")
    t0 = time.monotonic()
    for s in idle + half:
        assert _read_all(s, until=8.0) == b""  # closed by the server, nothing sent
        s.close()
    assert time.monotonic() - t0 < 8.0
    # the server still answers
    s = _connect(server)
    s.sendall(b"GET /api/participants/AAAAAAAAAAAAAAAAAAAAAAAA HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    assert _read_all(s).startswith(b"HTTP/1.1 404")
    s.close()


def test_chunked_body_is_never_run_as_a_request(server):
    smuggled = (b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: 2\r\n\r\n{}")
    body = b"%x\r\n%s\r\n0\r\n\r\n" % (len(smuggled), smuggled)
    s = _connect(server)
    s.sendall(b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Transfer-Encoding: chunked\r\n\r\n" + body)
    reply = _read_all(s, until=5.0)
    s.close()
    assert reply.startswith(b"HTTP/1.1 411")
    assert reply.count(b"HTTP/1.1 ") == 1  # one answer: the body was not a second request
    assert _n_participants(server) == 0


def test_fifty_simultaneous_starts_all_succeed(server):
    n = 50
    barrier = threading.Barrier(n)
    results: list = [None] * n

    def start(k: int) -> None:
        barrier.wait()
        try:
            s = _connect(server)
            s.sendall(b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 2\r\nConnection: close\r\n\r\n{}")
            results[k] = _read_all(s, until=20.0)
            s.close()
        except OSError as exc:
            results[k] = exc

    threads = [threading.Thread(target=start, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    failed = [r for r in results if not (isinstance(r, bytes) and r.startswith(b"HTTP/1.1 201"))]
    assert not failed, failed[:3]
    assert _n_participants(server) == n


def test_port_in_use_is_one_clear_error(stimdir, tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    try:
        with pytest.raises(HierfaceError, match=f"cannot listen on port {port}"):
            make_server(stimdir, tmp_path / "a.sqlite", port=port, admin_token=TOKEN)
        from hierface.cli import main

        code = main(["mcgurk", "serve", str(stimdir), "--db", str(tmp_path / "b.sqlite"), "--port", str(port)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code != 0 and len(err) == 1 and err[0].startswith(f"hierface: error: cannot listen on port {port}")
    finally:
        busy.close()


def test_participant_ids_never_start_with_a_dash(monkeypatch, stimdir, tmp_path):
    assert not any(new_participant_id().startswith("-") for _ in range(2000))
    # even when the random source gives a leading dash first
    given = iter(["-" + "A" * 23, "B" * 24])
    monkeypatch.setattr(server_mod.secrets, "token_urlsafe", lambda n: next(given))
    assert new_participant_id() == "B" * 24
    monkeypatch.undo()
    # the export keeps ids exactly as stored; free text keeps its formula guard
    srv = make_server(stimdir, tmp_path / "c.sqlite", port=0, admin_token=TOKEN)
    try:
        pids = [srv.store.create_participant() for _ in range(200)]
        st = srv.store.state(pids[0])
        srv.store.answer(pids[0], {"phase": st["phase"], "position": st["position"], "response": "-vat"})
        rows = list(csv.reader(io.StringIO("\r\n".join(",".join(map(server_mod._csv_cell, r))
                                                      for r in srv.store.export_rows()))))
    finally:
        srv.server_close()
    assert rows[1][0] == pids[0] and rows[1][10] == "'-vat"


def test_serve_command_prints_and_stops(stimdir, tmp_path, monkeypatch, capsys):
    """`mcgurk serve` binds, prints its URLs and returns when the server stops."""
    seen = {}

    def fake_forever(self):
        seen["url"] = self.url
        seen["json"] = json.dumps({"ok": True})

    monkeypatch.setattr(server_mod.ExperimentServer, "serve_forever", fake_forever)
    args = argparse.Namespace(stimdir=str(stimdir), db=str(tmp_path / "d.sqlite"), host="127.0.0.1", port=0,
                              admin_token=TOKEN)
    assert mcgurk_cmd._serve(args) == 0
    out = capsys.readouterr().out
    assert seen["url"] in out and f"admin?token={TOKEN}" in out
