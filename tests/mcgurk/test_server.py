"""The experiment server: the happy path over HTTP, persistence, and every refused request."""

from __future__ import annotations

import csv
import http.client
import io
import json
import sqlite3
import threading

import pytest

from hierface.errors import HierfaceError, InputFileError
from hierface.mcgurk.server import make_server

from . import make_fake_stimdir

TOKEN = "s3cret-admin-token"


@pytest.fixture(scope="module")
def stimdir(tmp_path_factory):
    return make_fake_stimdir(tmp_path_factory.mktemp("stim") / "stim", sizes=((32, 24), (64, 48)),
                             duration_s=0.2)[0]


@pytest.fixture()
def server(stimdir, tmp_path):
    srv = make_server(stimdir, tmp_path / "exp.sqlite", port=0, admin_token=TOKEN)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    th.join(5)


def req(srv, method, path, body=None, *, raw=None, headers=None):
    host, port = srv.server_address[:2]
    c = http.client.HTTPConnection(host, port, timeout=10)
    h = dict(headers or {})
    data = raw
    if body is not None:
        data = json.dumps(body).encode()
        h.setdefault("Content-Type", "application/json")
    c.request(method, path, body=data, headers=h)
    r = c.getresponse()
    payload = r.read()
    c.close()
    return r.status, payload, r


def jreq(srv, method, path, body=None, **kw):
    status, payload, _ = req(srv, method, path, body, **kw)
    return status, (json.loads(payload) if payload else None)


def answer(srv, st, text="bat"):
    return jreq(srv, "POST", f"/api/participants/{st['participant_id']}/responses",
                {"phase": st["phase"], "position": st["position"], "response": text, "plays": 1})


def test_binds_to_localhost_and_serves_the_page(server):
    assert server.server_address[0] == "127.0.0.1"
    status, body, r = req(server, "GET", "/")
    assert status == 200 and b"Which word did you hear?" in body
    assert "default-src 'self'" in r.getheader("Content-Security-Policy")
    assert req(server, "GET", "/static/app.js")[0] == 200
    assert req(server, "GET", "/static/../server.py")[0] == 404
    assert req(server, "GET", "/nothing")[0] == 404


def test_full_participant_flow_and_admin(server, stimdir, tmp_path):
    status, st = jreq(server, "POST", "/api/participants", {})
    assert status == 201 and st["phase"] == "example" and st["position"] == 0
    pid = st["participant_id"]
    assert len(pid) >= 22
    # the video URL says nothing about the stimulus
    assert st["video"]["url"] == f"/media/{pid}/example/0.mp4"
    status, data, r = req(server, "GET", st["video"]["url"])
    assert status == 200 and r.getheader("Content-Type") == "video/mp4" and data[4:8] == b"ftyp"
    status, part, r = req(server, "GET", st["video"]["url"], headers={"Range": "bytes=0-99"})
    assert status == 206 and len(part) == 100 and r.getheader("Content-Range").endswith(f"/{len(data)}")
    assert req(server, "GET", st["video"]["url"], headers={"Range": f"bytes={len(data) + 5}-"})[0] == 416
    # a clip further ahead cannot be fetched
    assert req(server, "GET", f"/media/{pid}/trial/3.mp4")[0] == 404
    seen = []
    while st["phase"] in ("example", "trial"):
        if st["phase"] == "trial":
            seen.append(st["position"])
        status, st = answer(server, st, "<script>alert(1)</script>" if st["position"] == 0 else "=vat")
        assert status == 200, st
    assert seen == list(range(12)) and st["phase"] == "questions" and len(st["questions"]) == 3
    status, st2 = jreq(server, "POST", f"/api/participants/{pid}/questions",
                       {"q1": "yes", "q1_comment": "<img src=x onerror=alert(1)>", "q2": "no", "q3": "no"})
    assert status == 200 and st2["phase"] == "done"
    # answered twice
    assert jreq(server, "POST", f"/api/participants/{pid}/questions", {"q1": "yes", "q2": "no", "q3": "no"})[0] == 409
    # the order is a permutation of every trial, different between participants (with high probability)
    db = sqlite3.connect(server.store.path)
    order = json.loads(db.execute("SELECT trial_order FROM participants WHERE id=?", (pid,)).fetchone()[0])
    assert sorted(order) == sorted(r[0] for r in db.execute("SELECT id FROM stimuli WHERE phase='trial'"))
    n = db.execute("SELECT COUNT(*) FROM responses WHERE participant_id=?", (pid,)).fetchone()[0]
    assert n == 14
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    # admin page escapes participant text, needs the token
    assert req(server, "GET", "/admin")[0] == 401
    assert req(server, "GET", "/admin?token=wrong")[0] == 403
    assert req(server, "GET", "/admin/export.csv")[0] == 401
    assert req(server, "GET", "/admin/export.csv?token=nope")[0] == 403
    status, page, _ = req(server, "GET", f"/admin?token={TOKEN}")
    assert status == 200 and pid.encode() in page and b"<script>" not in page
    status, body, r = req(server, "GET", "/admin/export.csv", headers={"Authorization": f"Bearer {TOKEN}"})
    assert status == 200 and r.getheader("Content-Type").startswith("text/csv")
    rows = list(csv.reader(io.StringIO(body.decode())))
    assert rows[0][:4] == ["participant_id", "phase", "position", "stimulus_id"]
    trial_rows = [x for x in rows[1:] if x[1] == "trial"]
    assert len(trial_rows) == 12 and len([x for x in rows[1:] if x[1] == "question"]) == 3
    assert {x[10] for x in trial_rows} == {"<script>alert(1)</script>", "'=vat"}  # no spreadsheet formulas
    assert sorted(x[3] for x in trial_rows) == sorted(order)


def test_state_survives_a_server_restart(stimdir, tmp_path):
    db = tmp_path / "persist.sqlite"
    srv = make_server(stimdir, db, port=0, admin_token=TOKEN)
    pid = srv.store.create_participant()
    st = srv.store.state(pid)
    for _ in range(4):
        st = srv.store.answer(pid, {"phase": st["phase"], "position": st["position"], "response": "mat"})
    srv.server_close()  # as if it crashed after the answers were committed
    srv2 = make_server(stimdir, db, port=0, admin_token=TOKEN)
    st2 = srv2.store.state(pid)
    assert (st2["phase"], st2["position"], st2["trials_done"]) == ("trial", 2, 2)
    srv2.server_close()


def test_refused_requests(server):
    st = jreq(server, "POST", "/api/participants", {})[1]
    pid = st["participant_id"]
    url = f"/api/participants/{pid}/responses"
    # unknown and malformed participant ids
    assert jreq(server, "GET", "/api/participants/AAAAAAAAAAAAAAAAAAAAAAAA")[0] == 404
    assert jreq(server, "GET", "/api/participants/x'%3BDROP%20TABLE%20responses%3B--")[0] == 404
    assert jreq(server, "POST", "/api/participants/AAAAAAAAAAAAAAAAAAAAAAAA/responses",
                {"phase": "example", "position": 0, "response": "x"})[0] == 404
    # out of order, forged phase/position, answered twice
    assert jreq(server, "POST", url, {"phase": "trial", "position": 0, "response": "x"})[0] == 409
    assert jreq(server, "POST", url, {"phase": "example", "position": 1, "response": "x"})[0] == 409
    assert jreq(server, "POST", url, {"phase": "bonus", "position": 0, "response": "x"})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": "0", "response": "x"})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": -1, "response": "x"})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "x", "stimulus_id": "a"})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "  "})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "x" * 101})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "a\nb"})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "x", "plays": True})[0] == 400
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "ok"})[0] == 200
    assert jreq(server, "POST", url, {"phase": "example", "position": 0, "response": "again"})[0] == 409
    # questions before the trials are done
    assert jreq(server, "POST", f"/api/participants/{pid}/questions", {"q1": "yes", "q2": "no", "q3": "no"})[0] == 409
    assert jreq(server, "POST", f"/api/participants/{pid}/questions", {"q1": "maybe", "q2": "no", "q3": "no"})[0] == 400
    # bodies: oversize, not JSON, not an object, wrong content type, no length
    status, _, _ = req(server, "POST", url, raw=b"{" + b" " * 5000 + b"}", headers={"Content-Type": "application/json"})
    assert status == 413
    assert req(server, "POST", url, raw=b"not json", headers={"Content-Type": "application/json"})[0] == 400
    assert req(server, "POST", url, raw=b"[1, 2]", headers={"Content-Type": "application/json"})[0] == 400
    assert req(server, "POST", url, raw=b"\xff\xfe", headers={"Content-Type": "application/json"})[0] == 400
    assert req(server, "POST", url, raw=b'{"phase": "example"}', headers={"Content-Type": "text/plain"})[0] == 415
    host, port = server.server_address[:2]
    c = http.client.HTTPConnection(host, port, timeout=10)
    c.putrequest("POST", url)
    c.putheader("Content-Type", "application/json")
    c.endheaders()
    assert c.getresponse().status == 411
    c.close()
    assert req(server, "PUT", url, raw=b"{}")[0] == 405
    # nothing of the refused requests was stored
    db = sqlite3.connect(server.store.path)
    assert db.execute("SELECT response FROM responses WHERE participant_id=?", (pid,)).fetchall() == [("ok",)]


def test_database_of_another_stimulus_set_is_refused(stimdir, tmp_path):
    db = tmp_path / "x.sqlite"
    make_server(stimdir, db, port=0, admin_token=TOKEN).server_close()
    other, _ = make_fake_stimdir(tmp_path / "other", sizes=((32, 24),), duration_s=0.2)
    with pytest.raises(InputFileError, match="different set of stimuli"):
        make_server(other, db, port=0, admin_token=TOKEN)
    with pytest.raises(HierfaceError, match="too short"):
        make_server(stimdir, tmp_path / "y.sqlite", port=0, admin_token="abc")
    with pytest.raises(InputFileError, match="manifest"):
        make_server(tmp_path, tmp_path / "z.sqlite", port=0)
