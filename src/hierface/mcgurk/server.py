"""The web experiment of thesis Sec. 12.3: a standard-library HTTP server and an SQLite database.

Participants open the experiment page, read the instructions, do two unscored practice trials,
then see every stimulus once in their own random order; for each they may replay the clip, then
type the word they heard. Three end questions follow. Every answer is committed to SQLite
(write-ahead log, ``synchronous=FULL``) the moment it is given, so a reload, a closed tab or a
server crash loses nothing: a participant resumes with their id (kept in the page's address and
local storage). Participant ids come from :func:`secrets.token_urlsafe` and the stimulus URLs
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
import hmac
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
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from hierface.errors import HierfaceError, InputFileError
from hierface.mcgurk.stimuli import load_manifest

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


class RequestError(Exception):
    """A refused request: HTTP status and a message for the client."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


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
        pid = secrets.token_urlsafe(18)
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


class _Handler(BaseHTTPRequestHandler):
    server: "ExperimentServer"
    protocol_version = "HTTP/1.1"
    server_version = "hierface-mcgurk"
    sys_version = ""

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's name
        log.debug("%s %s", self.address_string(), format % args)

    # ------------------------------------------------------------------ responses
    def _headers(self, status: int, ctype: str, length: int, *, extra: dict | None = None,
                 cache: str = "no-store") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", cache)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Content-Security-Policy",
                         "default-src 'self'; media-src 'self'; object-src 'none'; frame-ancestors 'none'")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()

    def _send(self, status: int, body: bytes, ctype: str, **kw) -> None:
        self._headers(status, ctype, len(body), **kw)
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj) -> None:
        self._send(status, json.dumps(obj).encode("utf-8"), "application/json; charset=utf-8")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": message})

    # ------------------------------------------------------------------ helpers
    def _read_json(self) -> dict:
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        length = self.headers.get("Content-Length")
        if self.headers.get("Transfer-Encoding"):
            raise RequestError(411, "send a Content-Length, not a chunked body")
        if length is None:
            raise RequestError(411, "Content-Length required")
        try:
            n = int(length)
        except ValueError:
            raise RequestError(400, "bad Content-Length") from None
        if n < 0:
            raise RequestError(400, "bad Content-Length")
        if n > MAX_BODY:
            self.close_connection = True
            raise RequestError(413, f"request body too large (at most {MAX_BODY} bytes)")
        raw = self.rfile.read(n)
        if ctype != "application/json":
            raise RequestError(415, "send JSON (Content-Type: application/json)")
        if not raw.strip():
            return {}
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise RequestError(400, "the body is not valid JSON") from None
        if not isinstance(obj, dict):
            raise RequestError(400, "the body must be a JSON object")
        return obj

    def _admin(self, query: dict) -> None:
        token = self.server.admin_token
        given = (query.get("token") or [None])[0] or self.headers.get("X-Admin-Token")
        auth = self.headers.get("Authorization", "")
        if not given and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        if not given:
            raise RequestError(401, "admin token required (?token=...)")
        if not hmac.compare_digest(given.encode("utf-8", "replace"), token.encode("utf-8")):
            raise RequestError(403, "wrong admin token")

    def _drain(self) -> None:
        """Read and discard a small request body we will not use (keeps the connection in sync)."""
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            n = 0
        if 0 < n <= MAX_BODY:
            self.rfile.read(n)
        elif n > MAX_BODY:
            self.close_connection = True

    # ------------------------------------------------------------------ routing
    def do_HEAD(self) -> None:  # noqa: N802
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802
        try:
            self._drain()
            self._route_get()
        except RequestError as exc:
            self._error(exc.status, exc.message)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception:  # a bug: log it, tell the client nothing internal
            log.exception("error serving %s", self.path)
            self._error(500, "internal error")

    def do_POST(self) -> None:  # noqa: N802
        try:
            self._route_post()
        except RequestError as exc:
            self._error(exc.status, exc.message)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception:
            log.exception("error serving %s", self.path)
            self._error(500, "internal error")

    def do_PUT(self) -> None:  # noqa: N802
        self._drain()
        self._error(405, "method not allowed")

    do_DELETE = do_PATCH = do_PUT  # noqa: N815

    def _route_get(self) -> None:
        url = urlsplit(self.path)
        path, query = url.path, parse_qs(url.query)
        store = self.server.store
        if path == "/favicon.ico":
            return self._send(204, b"", "image/x-icon", cache="max-age=86400")
        if path in ("/", "/index.html"):
            return self._static("index.html")
        if path.startswith("/static/"):
            return self._static(path[len("/static/"):])
        m = re.fullmatch(r"/api/participants/([^/]+)", path)
        if m:
            return self._json(200, store.state(m.group(1)))
        m = re.fullmatch(r"/media/([^/]+)/(example|trial)/(\d{1,6})\.mp4", path)
        if m:
            rel = store.media_file(m.group(1), m.group(2), int(m.group(3)))
            return self._file(self.server.stimdir / rel)
        if path == "/admin":
            self._admin(query)
            return self._send(200, self._admin_page(query["token"][0] if "token" in query else "").encode("utf-8"),
                              "text/html; charset=utf-8")
        if path == "/admin/progress.json":
            self._admin(query)
            return self._json(200, {"participants": store.progress()})
        if path == "/admin/export.csv":
            self._admin(query)
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\r\n")
            for row in store.export_rows():
                w.writerow([_csv_cell(v) for v in row])
            return self._send(200, buf.getvalue().encode("utf-8"), "text/csv; charset=utf-8",
                              extra={"Content-Disposition": 'attachment; filename="mcgurk_responses.csv"'})
        raise RequestError(404, "not found")

    def _route_post(self) -> None:
        path = urlsplit(self.path).path
        store = self.server.store
        if path == "/api/participants":
            self._read_json()
            pid = store.create_participant()
            return self._json(201, store.state(pid))
        m = re.fullmatch(r"/api/participants/([^/]+)/(responses|questions)", path)
        if m:
            body = self._read_json()
            if m.group(2) == "responses":
                return self._json(200, store.answer(m.group(1), body))
            return self._json(200, store.answer_questions(m.group(1), body))
        self._drain()
        raise RequestError(404, "not found")

    def _static(self, name: str) -> None:
        if name not in STATIC_FILES:
            raise RequestError(404, "not found")
        body = (STATIC_DIR / name).read_bytes()
        self._send(200, body, STATIC_FILES[name], cache="no-cache")

    def _file(self, path: Path) -> None:
        size = path.stat().st_size
        rng = self.headers.get("Range")
        start, end, status = 0, size - 1, 200
        if rng:
            m = re.fullmatch(r"bytes=(\d*)-(\d*)", rng.strip())
            if not m or (not m.group(1) and not m.group(2)):
                return self._send(416, b"", "text/plain", extra={"Content-Range": f"bytes */{size}"})
            if m.group(1):
                start = int(m.group(1))
                end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
            else:  # suffix range: the last N bytes
                start = max(0, size - int(m.group(2)))
            if start > end or start >= size:
                return self._send(416, b"", "text/plain", extra={"Content-Range": f"bytes */{size}"})
            status = 206
        extra = {"Accept-Ranges": "bytes"}
        if status == 206:
            extra["Content-Range"] = f"bytes {start}-{end}/{size}"
        self._headers(status, "video/mp4", end - start + 1, extra=extra, cache="private, max-age=3600")
        if self.command == "HEAD":
            return
        with open(path, "rb") as fh:
            fh.seek(start)
            left = end - start + 1
            while left > 0:
                chunk = fh.read(min(65536, left))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)

    def _admin_page(self, token: str) -> str:
        rows = self.server.store.progress()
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
            f"{len(self.server.store.trials)} trials each.</p>"
            f"<p><a href='/admin/export.csv?token={q}'>Export every response (CSV)</a></p>"
            "<table><thead><tr><th>participant</th><th>started</th><th>practice</th><th>trials</th>"
            f"<th>questions</th><th>finished</th></tr></thead><tbody>{body}</tbody></table></main></body></html>")


class ExperimentServer(ThreadingHTTPServer):
    """The experiment's HTTP server. Use :func:`make_server`."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], stimdir: Path, store: ExperimentStore, admin_token: str) -> None:
        super().__init__(address, _Handler)
        self.stimdir = stimdir
        self.store = store
        self.admin_token = admin_token

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in str(host) else host
        return f"http://{host}:{port}/"

    def server_close(self) -> None:
        super().server_close()
        self.store.close()


def make_server(stimdir: str | os.PathLike, db: str | os.PathLike, *, host: str = "127.0.0.1", port: int = 8000,
                admin_token: str | None = None) -> ExperimentServer:
    """Open the database, check the stimuli and bind the server (``port=0``: any free port).

    Returns the server (not yet serving: call ``serve_forever()``); its ``admin_token`` is
    ``admin_token`` or a new random one.
    """
    d = Path(stimdir)
    manifest = load_manifest(d)
    token = admin_token if admin_token else secrets.token_urlsafe(24)
    if len(token) < 8:
        raise HierfaceError("the admin token is too short: use at least 8 characters (or leave it out for a random one)")
    store = ExperimentStore(db, manifest)
    try:
        return ExperimentServer((host, int(port)), d.resolve(), store, token)
    except OSError as exc:
        store.close()
        raise HierfaceError(f"cannot listen on {host}:{port} ({exc.strerror}); choose another --port") from None
