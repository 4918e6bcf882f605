"""``hierface serve``: the talking head live in a browser, over one WebSocket per stream.

Routes (protocol in docs/live.md):

``GET  /``          the page (talk through the microphone, play a file, say a text, behaviours)
``GET  /info``      JSON: methods, default lookahead, frame size, sessions running and allowed
``WS   /ws``        a live stream: JSON start message, binary PCM chunks in; stamped JPEG frames
                    and JSON status out
``POST /animate``   an audio file in, an MP4 out (the model stays loaded)
``POST /say``       ``{"text": ...}`` in, a 16 kHz WAV of espeak-ng speech out

Without a token only this machine may connect (HTTP 403, WebSocket close 1008); with
``token`` every route needs it (``?token=``, ``X-Token`` or ``Authorization: Bearer``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import math
import struct
import tempfile
import threading
from pathlib import Path

import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from hierface.errors import HierfaceError
from hierface.web.auth import check_access
from hierface.web.http import EXCEPTION_HANDLERS, RequestError, SecurityHeaders, read_body, read_json

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
STATIC_FILES = {"live.js": "text/javascript; charset=utf-8", "live.css": "text/css; charset=utf-8"}
CSP = ("default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; connect-src 'self' ws: wss:; "
       "object-src 'none'; frame-ancestors 'none'")

#: frame message header: magic, frame index (uint32), audio-clock time in s (float64), little-endian
FRAME_MAGIC = b"HFV1"
FRAME_HEADER = struct.Struct("<4sId")
MAX_AUDIO_MESSAGE = 65536  # bytes of PCM in one WebSocket message (~2 s at 16 kHz)
MAX_TEXT_MESSAGE = 4096
MAX_UPLOAD = 50 * 1024 * 1024  # POST /animate body
MAX_SAY_CHARS = 500
START_TIMEOUT_S = 10.0
MAX_LAG_S = 2.0  # a stream this far behind its audio is stopped ("cannot keep up"), never silently degraded
SAMPLE_RATE = 16000

# WebSocket close codes (RFC 6455 Sec. 7.4.1)
CLOSE_NORMAL, CLOSE_POLICY, CLOSE_UNSUPPORTED, CLOSE_INVALID = 1000, 1008, 1003, 1007
CLOSE_TOO_BIG, CLOSE_INTERNAL, CLOSE_TRY_LATER = 1009, 1011, 1013

START_KEYS = {"type", "sample_rate", "channels", "format", "method", "lookahead_ms", "fps", "quality", "params"}


class StreamClosed(Exception):
    """End a stream with a WebSocket close code and reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


def pack_frame(index: int, time_s: float, jpeg: bytes) -> bytes:
    """One frame message: :data:`FRAME_HEADER` then the JPEG bytes."""
    return FRAME_HEADER.pack(FRAME_MAGIC, index, time_s) + jpeg


def unpack_frame(message: bytes) -> tuple[int, float, bytes]:
    """``(index, time_s, jpeg)`` of a frame message."""
    magic, index, t = FRAME_HEADER.unpack_from(message)
    if magic != FRAME_MAGIC:
        raise ValueError("not a hierface frame message")
    return index, t, message[FRAME_HEADER.size:]


def parse_start(text: str):
    """The :class:`~hierface.live.session.SessionOptions` of a start message (raises StreamClosed)."""
    from hierface.live.session import SessionOptions

    try:
        msg = json.loads(text)
    except json.JSONDecodeError:
        raise StreamClosed(CLOSE_INVALID, "the start message is not valid JSON") from None
    if not isinstance(msg, dict) or msg.get("type", "start") != "start":
        raise StreamClosed(CLOSE_POLICY, 'the first message must be {"type": "start", "sample_rate": 16000, ...}')
    unknown = set(msg) - START_KEYS
    if unknown:
        raise StreamClosed(CLOSE_POLICY, f"unknown start field(s): {', '.join(sorted(unknown))}")
    if msg.get("sample_rate", SAMPLE_RATE) != SAMPLE_RATE or msg.get("channels", 1) != 1 or \
            msg.get("format", "pcm_s16le") != "pcm_s16le":
        raise StreamClosed(CLOSE_UNSUPPORTED, "send mono pcm_s16le audio at 16000 Hz")
    method = msg.get("method")
    if method is not None and not isinstance(method, str):
        raise StreamClosed(CLOSE_POLICY, "method must be a string")
    look = msg.get("lookahead_ms")
    if look is not None and (not isinstance(look, (int, float)) or isinstance(look, bool) or not math.isfinite(look)
                             or not 0 <= look <= 2000):
        raise StreamClosed(CLOSE_POLICY, "lookahead_ms must be a number 0..2000")
    fps = msg.get("fps", 25)
    if fps not in (25, 50):
        raise StreamClosed(CLOSE_POLICY, "fps must be 25 or 50")
    quality = msg.get("quality", 80)
    if not isinstance(quality, int) or isinstance(quality, bool) or not 10 <= quality <= 100:
        raise StreamClosed(CLOSE_POLICY, "quality must be an integer 10..100")
    params = msg.get("params", False)
    if not isinstance(params, bool):
        raise StreamClosed(CLOSE_POLICY, "params must be true or false")
    return SessionOptions(method=method, lookahead_ms=look, fps=int(fps), quality=quality, params=params)


class LiveService:
    """The loaded model and the sessions running on it (at most ``max_sessions``).

    ``POST /animate`` requests run one at a time (``batch_lock``) on renderers kept across requests
    (:meth:`batch_renderer`): preparing one (the reconstruction's folded model arrays, the background
    footage) costs about as much as rendering 8 s of speech.
    """

    def __init__(self, live, *, max_sessions: int = 2, token: str | None = None, max_lag_s: float = MAX_LAG_S,
                 batch: int | None = None, hold_ms: float | None = 0.0) -> None:
        from hierface.live import LIVE_BATCH

        self.live = live
        self.batch = LIVE_BATCH if batch is None else int(batch)  # frames a stream reconstructs together
        self.hold_ms = hold_ms  # how long a due frame may wait for its batch (None: the batch's periods)
        self.max_sessions = int(max_sessions)
        self.max_lag_s = float(max_lag_s)
        self.token = token
        self.sessions: set = set()
        self.lock = threading.Lock()
        self.batch_lock = threading.Lock()
        self._renderers: dict[tuple[int, str], object] = {}

    def info(self) -> dict:
        live = self.live
        pred = live.predictor()
        fs = live.model.manifest.get("corpus", {}).get("frame_size")
        return {"methods": [m for m in live.synth.methods if m in ("regress", "sam")], "method": live.method(),
                "lookahead_ms": 20 * live.lookahead_frames(None, None), "max_lookahead_ms": 20 * pred.future,
                "fps": [25, 50], "sample_rate": SAMPLE_RATE, "frame_size": fs,
                "behaviours": list(live.behaviours),
                "sessions": len(self.sessions), "max_sessions": self.max_sessions}

    def batch_renderer(self, fps: int, background: str):
        """The :class:`~hierface.render.renderer.Renderer` ``POST /animate`` uses for ``fps`` and ``background``
        ("corpus" or "none"), made on first use and kept; every one shares one reconstructor.

        Call it holding ``batch_lock``: a renderer renders one video at a time.
        """
        from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer

        key = (int(fps), str(background))
        renderer = self._renderers.get(key)
        if renderer is None:
            shared = next(iter(self._renderers.values()), None)
            # an MP4 keeps chroma at half resolution: the same chroma grid as render_video's renderers
            options = {"chroma_step": VIDEO_CHROMA_STEP} if shared is None else {"reconstructor": shared.rec}
            renderer = make_renderer(self.live.model, fps=fps, background=background, background_mode="pingpong",
                                     **options)
            self._renderers[key] = renderer
        return renderer

    def reserve(self, key) -> bool:
        with self.lock:
            if len(self.sessions) >= self.max_sessions:
                return False
            self.sessions.add(key)
            return True

    def release(self, key) -> None:
        with self.lock:
            self.sessions.discard(key)


async def _receive(ws: WebSocket, timeout: float | None = None) -> dict:
    msg = await (asyncio.wait_for(ws.receive(), timeout) if timeout else ws.receive())
    if msg["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(msg.get("code", 1000))
    return msg


def _pcm(data: bytes) -> np.ndarray:
    if len(data) > MAX_AUDIO_MESSAGE:
        raise StreamClosed(CLOSE_TOO_BIG, f"audio message too big: at most {MAX_AUDIO_MESSAGE} bytes")
    if len(data) % 2:
        raise StreamClosed(CLOSE_INVALID, "PCM messages must hold whole 16-bit samples (an even number of bytes)")
    return np.frombuffer(data, dtype="<i2").astype(np.float32) / 32768.0


async def stream_endpoint(ws: WebSocket, service: LiveService) -> None:
    """One live stream (see docs/live.md for the protocol)."""
    from hierface.live.session import LiveSession

    await ws.accept()
    try:
        check_access(ws, service.token)
    except RequestError as exc:
        await ws.close(code=CLOSE_POLICY, reason=exc.message)
        return
    key = object()
    if not service.reserve(key):
        await ws.send_text(json.dumps({"type": "busy", "message": f"server busy: {service.max_sessions} stream(s) "
                                       "already running; try again later"}))
        await ws.close(code=CLOSE_TRY_LATER, reason="server busy")
        return
    loop = asyncio.get_running_loop()
    out: asyncio.Queue = asyncio.Queue()
    session = None
    sender = None
    try:
        try:
            first = await _receive(ws, START_TIMEOUT_S)
        except asyncio.TimeoutError:
            raise StreamClosed(CLOSE_POLICY, f"no start message within {START_TIMEOUT_S:.0f} s") from None
        if first.get("text") is None:
            raise StreamClosed(CLOSE_UNSUPPORTED, "the first message must be the JSON start message")
        if len(first["text"]) > MAX_TEXT_MESSAGE:
            raise StreamClosed(CLOSE_TOO_BIG, f"text messages are at most {MAX_TEXT_MESSAGE} bytes")
        options = dataclasses.replace(parse_start(first["text"]), batch=service.batch, hold_ms=service.hold_ms)

        def on_frame(frame) -> None:
            loop.call_soon_threadsafe(out.put_nowait, ("frame", frame))

        def on_done(error) -> None:
            loop.call_soon_threadsafe(out.put_nowait, ("done", error))

        try:
            session = await run_in_threadpool(LiveSession, service.live, options, on_frame=on_frame, on_done=on_done)
        except HierfaceError as exc:
            raise StreamClosed(CLOSE_POLICY, str(exc)[:120]) from None
        session.start()
        await ws.send_text(json.dumps({"type": "ready", "method": session.method, "fps": session.fps,
                                       "lookahead_ms": 20 * session.lookahead, "sample_rate": SAMPLE_RATE,
                                       "batch": session.batch, "batch_hold_ms": round(1000 * session.hold_s, 1),
                                       "frame_format": "jpeg", "header": "<4sId: HFV1, index, audio time (s)"}))
        sender = asyncio.create_task(_send_frames(ws, out, session, service))
        while True:
            msg = await _receive(ws)
            if sender.done():
                break
            if msg.get("bytes") is not None:
                session.feed(_pcm(msg["bytes"]))
                if session.lag_s > service.max_lag_s:
                    raise StreamClosed(CLOSE_TRY_LATER, "server overloaded: the stream fell more than "
                                                        f"{service.max_lag_s:g} s behind its audio")
                continue
            text = msg.get("text") or ""
            if len(text) > MAX_TEXT_MESSAGE:
                raise StreamClosed(CLOSE_TOO_BIG, f"text messages are at most {MAX_TEXT_MESSAGE} bytes")
            try:
                cmd = json.loads(text)
            except json.JSONDecodeError:
                raise StreamClosed(CLOSE_INVALID, "text messages must be JSON") from None
            kind = cmd.get("type") if isinstance(cmd, dict) else None
            if kind == "end":
                session.end()
                await sender  # sends the last frames, then the end message, and closes
                return
            if kind == "behaviour":
                try:
                    session.behaviour(str(cmd.get("name")))
                except HierfaceError as exc:
                    await ws.send_text(json.dumps({"type": "error", "message": str(exc)}))
                continue
            raise StreamClosed(CLOSE_POLICY, f"unknown message type {kind!r} (expected behaviour or end)")
        await sender
    except StreamClosed as exc:
        await _close(ws, exc.code, exc.reason)
    except WebSocketDisconnect:
        pass
    finally:
        if sender is not None and not sender.done():
            sender.cancel()
        if session is not None:
            await run_in_threadpool(session.close)
        service.release(key)


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    try:
        await ws.close(code=code, reason=reason[:120])
    except (RuntimeError, WebSocketDisconnect, OSError):
        pass


async def _send_frames(ws: WebSocket, out: asyncio.Queue, session, service: LiveService) -> None:
    """Send frames as the worker makes them, a status message every second, and the end."""
    try:
        await _send_loop(ws, out, session, service)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went away; the endpoint cleans up


async def _send_loop(ws: WebSocket, out: asyncio.Queue, session, service: LiveService) -> None:
    next_status = asyncio.get_running_loop().time() + 1.0
    while True:
        try:
            kind, item = await asyncio.wait_for(out.get(), 0.5)
        except asyncio.TimeoutError:
            kind, item = None, None
        now = asyncio.get_running_loop().time()
        if now >= next_status:
            next_status = now + 1.0
            await ws.send_text(json.dumps({"type": "status", "frames": session.frames_out,
                                           "audio_s": round(session.audio_s, 3), "lag_s": round(session.lag_s, 3),
                                           "sessions": len(service.sessions)}))
        if kind == "frame":
            if session.options.params and item.rows is not None:
                await ws.send_text(json.dumps({"type": "params", "index": item.index, "node": session.live.node,
                                               "rows": item.rows.tolist()}))
            await ws.send_bytes(pack_frame(item.index, item.time_s, item.jpeg))
        elif kind == "done":
            if item is not None:
                await _close(ws, CLOSE_INTERNAL, "internal error")
                return
            await ws.send_text(json.dumps({"type": "end", "frames": session.frames_out,
                                           "audio_s": round(session.audio_s, 3),
                                           "batches": {str(k): v for k, v in sorted(session.batch_sizes.items())}}))
            await _close(ws, CLOSE_NORMAL, "end of stream")
            return


def _static(name: str) -> Response:
    if name not in STATIC_FILES:
        raise RequestError(404, "not found")
    return Response((STATIC_DIR / name).read_bytes(), media_type=STATIC_FILES[name],
                    headers={"Cache-Control": "no-cache"})


def live_app(service: LiveService) -> Starlette:
    """The ``hierface serve`` app for a :class:`LiveService`."""

    def guard(request: Request) -> None:
        check_access(request, service.token)

    async def index(request: Request) -> Response:
        guard(request)
        return Response((STATIC_DIR / "live.html").read_bytes(), media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})

    async def static_file(request: Request) -> Response:
        return _static(request.path_params["name"])

    async def info(request: Request) -> Response:
        guard(request)
        return JSONResponse(await run_in_threadpool(service.info))

    async def animate(request: Request) -> Response:
        guard(request)
        q = request.query_params
        method = q.get("method")
        try:
            look = float(q["lookahead_ms"]) if "lookahead_ms" in q else None
            fps = int(q.get("fps", 25))
        except ValueError:
            raise RequestError(400, "lookahead_ms and fps must be numbers") from None
        if fps not in (25, 50):
            raise RequestError(400, "fps must be 25 or 50")
        background = q.get("background", "corpus")
        if background not in ("corpus", "none"):
            raise RequestError(400, "background must be corpus or none")
        body = await read_body(request, max_bytes=MAX_UPLOAD, require_length=False)
        if not body:
            raise RequestError(400, "send the audio file as the request body")
        if not service.batch_lock.acquire(blocking=False):
            raise RequestError(503, "server busy: another /animate is running; try again later")
        try:
            mp4 = await run_in_threadpool(_animate_bytes, service, body, method=method, lookahead_ms=look,
                                          fps=fps, background=background)
        except HierfaceError as exc:
            raise RequestError(400, str(exc)) from None
        finally:
            service.batch_lock.release()
        return Response(mp4, media_type="video/mp4", headers={"Content-Disposition": 'inline; filename="talk.mp4"'})

    async def say(request: Request) -> Response:
        guard(request)
        body = await read_json(request, max_bytes=MAX_TEXT_MESSAGE)
        text = body.get("text")
        if not isinstance(text, str) or not text.strip() or len(text) > MAX_SAY_CHARS:
            raise RequestError(400, f"give a text of 1..{MAX_SAY_CHARS} characters")
        try:
            wav = await run_in_threadpool(_say_wav, text)
        except HierfaceError as exc:
            raise RequestError(400, str(exc)) from None
        return Response(wav, media_type="audio/wav")

    async def ws_route(ws: WebSocket) -> None:
        await stream_endpoint(ws, service)

    routes = [Route("/", index), Route("/static/{name}", static_file), Route("/info", info),
              Route("/animate", animate, methods=["POST"]), Route("/say", say, methods=["POST"]),
              WebSocketRoute("/ws", ws_route)]
    app = Starlette(routes=routes, exception_handlers=EXCEPTION_HANDLERS,
                    middleware=[Middleware(SecurityHeaders, csp=CSP)])
    app.state.service = service
    return app


def _animate_bytes(service: LiveService, body: bytes, *, method: str | None, lookahead_ms: float | None, fps: int,
                   background: str) -> bytes:
    """Audio file bytes -> MP4 bytes: the live computation for regress/sam, the offline one for hmcm
    (call it holding ``service.batch_lock``)."""
    from hierface.live.offline import animate_live
    from hierface.speech.audio import load_speech

    live = service.live
    with tempfile.TemporaryDirectory(prefix="hierface-animate-") as tmp:
        src = Path(tmp) / "speech.audio"
        src.write_bytes(body)
        audio, rate = load_speech(src)
        out = Path(tmp) / "talk.mp4"
        if method == "hmcm":
            from hierface.render.renderer import render_video
            from hierface.synthesis.animate import animation_tracks

            anim = animation_tracks(live.model, speech=src, method="hmcm")
            render_video(live.model, anim.tracks, out, rate=anim.rate, fps=fps, audio=anim.audio,
                         audio_rate=anim.audio_rate, progress=False, renderer=service.batch_renderer(fps, background))
        else:
            look = live.lookahead_frames(method, lookahead_ms)
            animate_live(live, audio, rate, out, method=method, lookahead=look, fps=fps,
                         renderer=service.batch_renderer(fps, background))
        return out.read_bytes()


def _say_wav(text: str) -> bytes:
    """espeak-ng speech of ``text`` as a 16 kHz mono 16-bit WAV."""
    import soundfile as sf

    from hierface.speech.audio import resample
    from hierface.synthspeaker.tts import synthesize

    utt = synthesize(text)
    audio = resample(utt.audio.astype(np.float32) / 32768.0, orig_rate=utt.rate, target_rate=SAMPLE_RATE)
    buf = io.BytesIO()
    sf.write(buf, np.clip(audio, -1, 1), SAMPLE_RATE, format="WAV", subtype="PCM_16")
    return buf.getvalue()
