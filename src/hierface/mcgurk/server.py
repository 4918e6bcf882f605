"""The web experiment of thesis Sec. 12.3: a starlette app (:mod:`hierface.web`) and an SQLite database.

Participants open the experiment page, read the instructions, do two unscored practice trials,
then see every stimulus once in their own random order; for each they may replay the clip, then
type the word they heard. Three end questions follow. Every answer is committed to SQLite
(write-ahead log, ``synchronous=FULL``) the moment it is given, so a reload, a closed tab or a
server crash loses nothing: a participant resumes with their id (kept in the page's address and
local storage). Participant ids come from :func:`secrets.token_urlsafe` (never starting with "-", so
the CSV export's spreadsheet guard never touches them) and the stimulus URLs
(``/media/<participant>/<phase>/<position>.mp4``) say nothing about which clip is real.

An admin page (``/admin?token=...``) shows progress; ``/admin/export.csv?token=...`` exports every
response; both need the admin token (missing: 401, wrong: 403). The server binds to 127.0.0.1
unless told otherwise.

JSON API (bodies at most :data:`MAX_BODY` bytes, ``Content-Type: application/json``):

``POST /api/participants``                          -> new participant, its state
``GET  /api/participants/<id>``                     -> state (phase, position, video URL ...)
``POST /api/participants/<id>/responses``           ``{"phase", "position", "response", "plays", "elapsed_ms"}``
``POST /api/participants/<id>/questions``           ``{"q1", "q1_comment", "q2", "q2_comment", "q3", "q3_comment"}``
"""

from __future__ import annotations

import csv
import html
import io
import json
import logging
import os
import re
import secrets
import sqlite3
import threading
import time
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from hierface.errors import HierfaceError, InputFileError
from hierface.mcgurk.stimuli import load_manifest
from hierface.web.auth import check_token
from hierface.web.http import EXCEPTION_HANDLERS, RequestError, SecurityHeaders, read_json
from hierface.web.server import REQUEST_TIMEOUT_S, WebServer, bind_socket

log = logging.getLogger(__name__)

MAX_BODY = 4096
MAX_RESPONSE_CHARS = 100
MAX_COMMENT_CHARS = 1000
STATIC_DIR = Path(__file__).with_name("static")
STATIC_FILES = {"app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8",
                "index.html": "text/html; charset=utf-8"}
PID_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")
PHASES = ("example", "trial")

#: The end-of-test questions of Sec. 12.3 (answered yes/no, each with an optional comment).
QUESTIONS = (
    ("q1", "Did you notice anything about the videos that you can comment on?"),
    ("q2", "Could you tell that some of the videos were computer generated?"),
    ("q3", "Did you use the replay button at all?"),
)

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS stimuli (
    id TEXT PRIMARY KEY, phase TEXT NOT NULL, position INTEGER, tuple_id TEXT NOT NULL, type TEXT NOT NULL,
    size TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, file TEXT NOT NULL,
    audio_word TEXT NOT NULL, video_word TEXT NOT NULL, mcgurk_word TEXT NOT NULL, duration_s REAL);
CREATE TABLE IF NOT EXISTS participants (
    id TEXT PRIMARY KEY, created_at TEXT NOT NULL, trial_order TEXT NOT NULL, n_trials INTEGER NOT NULL,
    finished_at TEXT);
CREATE TABLE IF NOT EXISTS responses (
    participant_id TEXT NOT NULL REFERENCES participants(id), phase TEXT NOT NULL, position INTEGER NOT NULL,
    stimulus_id TEXT NOT NULL REFERENCES stimuli(id), response TEXT NOT NULL, plays INTEGER NOT NULL,
    elapsed_ms INTEGER, answered_at TEXT NOT NULL, PRIMARY KEY (participant_id, phase, position));
CREATE TABLE IF NOT EXISTS questions (
    participant_id TEXT PRIMARY KEY REFERENCES participants(id), q1 TEXT NOT NULL, q1_comment TEXT NOT NULL,
    q2 TEXT NOT NULL, q2_comment TEXT NOT NULL, q3 TEXT NOT NULL, q3_comment TEXT NOT NULL,
    answered_at TEXT NOT NULL);
"""


def new_participant_id() -> str:
    """A random participant id (24 URL-safe characters, 144 bits) that never starts with "-".

    A leading "-" would make a spreadsheet read the id as a formula, so the CSV export would
    have to prefix it with "'" and it would match nothing in the database.
    """
    while True:
        pid = secrets.token_urlsafe(18)
        if not pid.startswith("-"):
            return pid


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class ExperimentStore:
    """The experiment's SQLite database (thread-safe: one connection behind a lock).

    Parameters
    ----------
    db : path of the SQLite file (created)
    manifest : the stimulus manifest (:func:`hierface.mcgurk.stimuli.load_manifest`)
    """

    def __init__(self, db: str | os.PathLike, manifest: dict) -> None:
        self.path = Path(db)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.conn = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None, timeout=30)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=FULL")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self.conn.executescript(SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise InputFileError(f"{self.path}: not a usable SQLite database ({exc}); give a new --db file") from None
        self.lock = threading.Lock()
        self._load_stimuli(manifest)

    def _load_stimuli(self, manifest: dict) -> None:
        rows = []
        for phase, entries in (("trial", manifest["stimuli"]), ("example", manifest.get("examples", []))):
            for k, e in enumerate(entries):
                rows.append((e["id"], phase, k if phase == "example" else None, e["tuple_id"], e["type"], e["size"],
                             int(e["width"]), int(e["height"]), e["file"], e["tuple"]["audio"], e["tuple"]["video"],
                             e["tuple"]["mcgurk"], float(e.get("duration_s", 0))))
        ids = sorted(r[0] for r in rows)
        with self.lock:
            have = [r[0] for r in self.conn.execute("SELECT id FROM stimuli ORDER BY id")]
            if have and have != ids:
                raise InputFileError(f"{self.path} holds an experiment with a different set of stimuli; give a new "
                                     "--db file for this stimulus folder (or the folder it was made for)")
            if not have:
                self.conn.execute("BEGIN IMMEDIATE")
                self.conn.executemany("INSERT INTO stimuli VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
                self.conn.execute("INSERT OR REPLACE INTO meta VALUES ('created', ?)", (_now(),))
                self.conn.execute("INSERT OR REPLACE INTO meta VALUES ('manifest_tuples_file', ?)",
                                  (str(manifest.get("tuples_file")),))
                self.conn.execute("COMMIT")
        self.trials = [r for r in rows if r[1] == "trial"]
        self.examples = sorted((r for r in rows if r[1] == "example"), key=lambda r: r[2])
        self.stim = {r[0]: r for r in rows}

    # ------------------------------------------------------------------ participants
    def create_participant(self) -> str:
        order = [r[0] for r in self.trials]
        secrets.SystemRandom().shuffle(order)
        pid = new_participant_id()
        with self.lock:
            self.conn.execute("INSERT INTO participants (id, created_at, trial_order, n_trials) VALUES (?,?,?,?)",
                              (pid, _now(), json.dumps(order), len(order)))
        log.info("new participant %s...", pid[:6])
        return pid

    def _participant(self, pid: str) -> tuple[list[str], str | None]:
        if not isinstance(pid, str) or not PID_RE.match(pid):
            raise RequestError(404, "unknown participant")
        row = self.conn.execute("SELECT trial_order, finished_at FROM participants WHERE id = ?", (pid,)).fetchone()
        if row is None:
            raise RequestError(404, "unknown participant")
        return json.loads(row[0]), row[1]

    def _counts(self, pid: str) -> tuple[int, int, bool]:
        n_ex = self.conn.execute("SELECT COUNT(*) FROM responses WHERE participant_id=? AND phase='example'",
                                 (pid,)).fetchone()[0]
        n_tr = self.conn.execute("SELECT COUNT(*) FROM responses WHERE participant_id=? AND phase='trial'",
                                 (pid,)).fetchone()[0]
        q = self.conn.execute("SELECT 1 FROM questions WHERE participant_id=?", (pid,)).fetchone() is not None
        return n_ex, n_tr, q

    def _state_locked(self, pid: str) -> dict:
        order, _ = self._participant(pid)
        n_ex, n_tr, answered = self._counts(pid)
        state = {"participant_id": pid, "n_examples": len(self.examples), "n_trials": len(order),
                 "examples_done": n_ex, "trials_done": n_tr, "video": None}
        if n_ex < len(self.examples):
            phase, pos, sid = "example", n_ex, self.examples[n_ex][0]
        elif n_tr < len(order):
            phase, pos, sid = "trial", n_tr, order[n_tr]
        else:
            state.update(phase="questions" if not answered else "done", position=None)
            if not answered:
                state["questions"] = [{"key": k, "text": t} for k, t in QUESTIONS]
            return state
        s = self.stim[sid]
        state.update(phase=phase, position=pos, video={"url": f"/media/{pid}/{phase}/{pos}.mp4", "width": s[6],
                                                       "height": s[7]})
        return state

    def state(self, pid: str) -> dict:
        with self.lock:
            return self._state_locked(pid)

    def media_file(self, pid: str, phase: str, position: int) -> str:
        """The stimulus file of a participant's trial (only the current one or one already answered)."""
        with self.lock:
            order, _ = self._participant(pid)
            n_ex, n_tr, _ = self._counts(pid)
        if phase == "example" and 0 <= position < len(self.examples) and position <= n_ex:
            return self.examples[position][8]
        if phase == "trial" and 0 <= position < len(order) and position <= n_tr and n_ex >= len(self.examples):
            return self.stim[order[position]][8]
        raise RequestError(404, "no such clip")

    def answer(self, pid: str, body: dict) -> dict:
        """Record one response (it must be the participant's next expected one)."""
        allowed = {"phase", "position", "response", "plays", "elapsed_ms"}
        if set(body) - allowed:
            raise RequestError(400, f"unexpected field(s): {', '.join(sorted(set(body) - allowed))}")
        phase, pos, text = body.get("phase"), body.get("position"), body.get("response")
        plays, elapsed = body.get("plays", 0), body.get("elapsed_ms")
        if phase not in PHASES:
            raise RequestError(400, "phase must be 'example' or 'trial'")
        if not isinstance(pos, int) or isinstance(pos, bool) or pos < 0:
            raise RequestError(400, "position must be a non-negative integer")
        if not isinstance(text, str) or not text.strip():
            raise RequestError(400, "type the word you heard")
        text = text.strip()
        if len(text) > MAX_RESPONSE_CHARS or any(ord(ch) < 32 for ch in text):
            raise RequestError(400, f"the answer must be one line of at most {MAX_RESPONSE_CHARS} characters")
        if not isinstance(plays, int) or isinstance(plays, bool) or not 0 <= plays <= 10000:
            raise RequestError(400, "plays must be an integer 0..10000")
        if elapsed is not None and (not isinstance(elapsed, int) or isinstance(elapsed, bool)
                                    or not 0 <= elapsed <= 86_400_000):
            raise RequestError(400, "elapsed_ms must be an integer number of milliseconds")
        with self.lock:
            state = self._state_locked(pid)
            if state["phase"] != phase or state["position"] != pos:
                if state["phase"] in ("questions", "done"):
                    raise RequestError(409, "every clip has been answered already")
                raise RequestError(409, f"this is not the current clip (expected {state['phase']} "
                                        f"{state['position']}); reload the page")
            order, _ = self._participant(pid)
            sid = self.examples[pos][0] if phase == "example" else order[pos]
            try:
                self.conn.execute("BEGIN IMMEDIATE")
                self.conn.execute("INSERT INTO responses VALUES (?,?,?,?,?,?,?,?)",
                                  (pid, phase, pos, sid, text, plays, elapsed, _now()))
                self.conn.execute("COMMIT")
            except sqlite3.IntegrityError:
                self.conn.execute("ROLLBACK")
                raise RequestError(409, "this clip has been answered already") from None
            return self._state_locked(pid)

    def answer_questions(self, pid: str, body: dict) -> dict:
        keys = [k for k, _ in QUESTIONS]
        allowed = set(keys) | {f"{k}_comment" for k in keys}
        if set(body) - allowed:
            raise RequestError(400, f"unexpected field(s): {', '.join(sorted(set(body) - allowed))}")
        vals = []
        for k in keys:
            v = body.get(k)
            c = body.get(f"{k}_comment", "")
            if v not in ("yes", "no"):
                raise RequestError(400, f"answer {k} with yes or no")
            if not isinstance(c, str) or len(c) > MAX_COMMENT_CHARS:
                raise RequestError(400, f"{k}_comment must be text of at most {MAX_COMMENT_CHARS} characters")
            vals += [v, c.strip()]
        with self.lock:
            state = self._state_locked(pid)
            if state["phase"] == "done":
                raise RequestError(409, "the questions have been answered already")
            if state["phase"] != "questions":
                raise RequestError(409, "answer every clip before the final questions")
            try:
                self.conn.execute("BEGIN IMMEDIATE")
                self.conn.execute("INSERT INTO questions VALUES (?,?,?,?,?,?,?,?)", (pid, *vals, _now()))
                self.conn.execute("UPDATE participants SET finished_at=? WHERE id=?", (_now(), pid))
                self.conn.execute("COMMIT")
            except sqlite3.IntegrityError:
                self.conn.execute("ROLLBACK")
                raise RequestError(409, "the questions have been answered already") from None
            return self._state_locked(pid)

    # ------------------------------------------------------------------ admin
    def progress(self) -> list[dict]:
        with self.lock:
            rows = self.conn.execute("SELECT id, created_at, n_trials, finished_at FROM participants "
                                     "ORDER BY created_at, id").fetchall()
            out = []
            for pid, created, n, fin in rows:
                n_ex, n_tr, q = self._counts(pid)
                out.append({"participant_id": pid, "created_at": created, "examples_done": n_ex,
                            "trials_done": n_tr, "n_trials": n, "questions": q, "finished_at": fin})
            return out

    def export_rows(self) -> list[list]:
        header = ["participant_id", "phase", "position", "stimulus_id", "tuple_id", "type", "size",
                  "audio_word", "video_word", "mcgurk_word", "response", "plays", "elapsed_ms", "answered_at"]
        with self.lock:
            rows = self.conn.execute(
                "SELECT r.participant_id, r.phase, r.position, r.stimulus_id, s.tuple_id, s.type, s.size, "
                "s.audio_word, s.video_word, s.mcgurk_word, r.response, r.plays, r.elapsed_ms, r.answered_at "
                "FROM responses r JOIN stimuli s ON s.id = r.stimulus_id "
                "ORDER BY r.participant_id, r.phase DESC, r.position").fetchall()
            qs = self.conn.execute("SELECT * FROM questions ORDER BY participant_id").fetchall()
        out = [header] + [list(r) for r in rows]
        for q in qs:
            pid = q[0]
            for i, (k, _) in enumerate(QUESTIONS):
                out.append([pid, "question", i, k, "", "", "", "", "", "", f"{q[1 + 2 * i]}: {q[2 + 2 * i]}".rstrip(": "),
                            "", "", q[7]])
        return out

    def close(self) -> None:
        with self.lock:
            self.conn.close()


def _csv_cell(v) -> str:
    """A CSV cell that a spreadsheet will not run as a formula."""
    s = "" if v is None else str(v)
    return "'" + s if s[:1] in ("=", "+", "-", "@", "\t", "\r") else s


def _admin_page(store: ExperimentStore, token: str) -> str:
    rows = store.progress()
    e = html.escape
    done = sum(1 for r in rows if r["finished_at"])
    body = "".join(
        f"<tr><td><code>{e(r['participant_id'])}</code></td><td>{e(str(r['created_at']))}</td>"
        f"<td>{r['examples_done']}</td><td>{r['trials_done']} / {r['n_trials']}</td>"
        f"<td>{'yes' if r['questions'] else 'no'}</td><td>{e(str(r['finished_at'] or ''))}</td></tr>"
        for r in rows)
    q = e(token, quote=True)
    return (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'><title>McGurk experiment - admin</title>"
        "<link rel='stylesheet' href='/static/style.css'></head><body><main class='admin'>"
        f"<h1>McGurk experiment</h1><p>{len(rows)} participant(s), {done} finished; "
        f"{len(store.trials)} trials each.</p>"
        f"<p><a href='/admin/export.csv?token={q}'>Export every response (CSV)</a></p>"
        "<table><thead><tr><th>participant</th><th>started</th><th>practice</th><th>trials</th>"
        f"<th>questions</th><th>finished</th></tr></thead><tbody>{body}</tbody></table></main></body></html>")


def experiment_app(stimdir: Path, store: ExperimentStore, admin_token: str) -> Starlette:
    """The experiment as a starlette app (pages, JSON API, media, admin); see the module docs."""

    def static(name: str) -> Response:
        if name not in STATIC_FILES:
            raise RequestError(404, "not found")
        return Response((STATIC_DIR / name).read_bytes(), media_type=STATIC_FILES[name],
                        headers={"Cache-Control": "no-cache"})

    async def index(request: Request) -> Response:
        return static("index.html")

    async def static_file(request: Request) -> Response:
        return static(request.path_params["name"])

    async def favicon(request: Request) -> Response:
        return Response(b"", status_code=204, media_type="image/x-icon", headers={"Cache-Control": "max-age=86400"})

    async def participant_state(request: Request) -> Response:
        return JSONResponse(await run_in_threadpool(store.state, request.path_params["pid"]))

    async def media(request: Request) -> Response:
        m = re.fullmatch(r"([^/]+)/(example|trial)/(\d{1,6})\.mp4", request.path_params["rest"])
        if not m:
            raise RequestError(404, "not found")
        rel = await run_in_threadpool(store.media_file, m.group(1), m.group(2), int(m.group(3)))
        return FileResponse(stimdir / rel, media_type="video/mp4", headers={"Cache-Control": "private, max-age=3600"})

    def admin_auth(request: Request) -> None:
        check_token(request, admin_token)

    async def admin(request: Request) -> Response:
        admin_auth(request)
        page = await run_in_threadpool(_admin_page, store, request.query_params.get("token", ""))
        return HTMLResponse(page)

    async def admin_progress(request: Request) -> Response:
        admin_auth(request)
        return JSONResponse({"participants": await run_in_threadpool(store.progress)})

    async def admin_export(request: Request) -> Response:
        admin_auth(request)
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\r\n")
        for row in await run_in_threadpool(store.export_rows):
            w.writerow([_csv_cell(v) for v in row])
        return Response(buf.getvalue().encode("utf-8"), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": 'attachment; filename="mcgurk_responses.csv"'})

    async def new_participant(request: Request) -> Response:
        await read_json(request, max_bytes=MAX_BODY)
        pid = await run_in_threadpool(store.create_participant)
        return JSONResponse(await run_in_threadpool(store.state, pid), status_code=201)

    async def responses(request: Request) -> Response:
        body = await read_json(request, max_bytes=MAX_BODY)
        return JSONResponse(await run_in_threadpool(store.answer, request.path_params["pid"], body))

    async def questions(request: Request) -> Response:
        body = await read_json(request, max_bytes=MAX_BODY)
        return JSONResponse(await run_in_threadpool(store.answer_questions, request.path_params["pid"], body))

    routes = [
        Route("/", index), Route("/index.html", index), Route("/favicon.ico", favicon),
        Route("/static/{name}", static_file),
        Route("/api/participants", new_participant, methods=["POST"]),
        Route("/api/participants/{pid}", participant_state),
        Route("/api/participants/{pid}/responses", responses, methods=["POST"]),
        Route("/api/participants/{pid}/questions", questions, methods=["POST"]),
        Route("/media/{rest:path}", media),
        Route("/admin", admin), Route("/admin/progress.json", admin_progress), Route("/admin/export.csv", admin_export),
    ]
    return Starlette(routes=routes, exception_handlers=EXCEPTION_HANDLERS, middleware=[Middleware(SecurityHeaders)])


class ExperimentServer(WebServer):
    """The experiment's web server (bound, not yet serving). Use :func:`make_server`."""

    def __init__(self, address: tuple[str, int], stimdir: Path, store: ExperimentStore, admin_token: str,
                 **options) -> None:
        self.stimdir = stimdir
        self.store = store
        self.admin_token = admin_token
        super().__init__(experiment_app(stimdir, store, admin_token), host=address[0], port=address[1],
                         on_close=store.close, **options)


def make_server(stimdir: str | os.PathLike, db: str | os.PathLike, *, host: str = "127.0.0.1", port: int = 8000,
                admin_token: str | None = None, request_timeout: float = REQUEST_TIMEOUT_S) -> ExperimentServer:
    """Open the database, check the stimuli and bind the server (``port=0``: any free port).

    Returns the server (not yet serving: call ``serve_forever()``); its ``admin_token`` is
    ``admin_token`` or a new random one. ``request_timeout``: seconds a connection may take to
    send a request's head before it is closed.

    Raises
    ------
    HierfaceError
        A short token, a bad stimulus folder or database, or ``cannot listen on port N``.
    """
    d = Path(stimdir)
    manifest = load_manifest(d)
    token = admin_token if admin_token else secrets.token_urlsafe(24)
    if len(token) < 8:
        raise HierfaceError("the admin token is too short: use at least 8 characters (or leave it out for a random one)")
    sock = bind_socket(host, int(port))  # before the database: a busy port must leave no --db file behind
    try:
        store = ExperimentStore(db, manifest)
    except BaseException:
        sock.close()
        raise
    try:
        return ExperimentServer((host, int(port)), d.resolve(), store, token, request_timeout=request_timeout,
                                sock=sock)
    except HierfaceError:
        store.close()
        sock.close()
        raise
