"""``hierface serve``: the talking head live in a browser (WebSocket stream, ``POST /animate``)."""

from __future__ import annotations

import argparse

from hierface.live import LIVE_BATCH, MAX_BATCH


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="serve the talking head live in a browser (talk, play a file, say text)",
        description="Load the model once and serve a web page at / (talk through the microphone, play an audio "
                    "file, say a typed text with espeak-ng, blink/wink/brow/smile buttons), a WebSocket stream at "
                    "/ws (PCM in, stamped JPEG frames out; docs/live.md) and POST /animate (audio in, MP4 out). "
                    "Without --token only this machine may connect.")
    p.add_argument("model", metavar="MODEL", help="model directory with a speech stage (sam or regress)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 = any free port)")
    p.add_argument("--token", metavar="T", help="require this token (?token=T) and accept other machines")
    p.add_argument("--keyframes", metavar="FILE", help="keyframe file played at the start of every stream")
    p.add_argument("--max-sessions", type=int, default=2, metavar="N",
                   help="streams at once; one more is told 'server busy' (default 2)")
    p.add_argument("--max-lag", type=float, default=2.0, metavar="S",
                   help="stop a stream (close 1013, 'server overloaded') that falls this far behind real time "
                        "(default 2 s)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="BLAS, OpenMP and OpenCV threads each stream's work may use (default 1: every stream "
                        "is a thread of its own, and more threads per stream only spin against each other)")
    p.add_argument("--batch", type=int, default=None, metavar="B",
                   help="reconstruct up to B due frames of a stream together (default %d; 1: each frame alone). "
                        "Without --batch-hold-ms a batch is what is already due, so a stream that keeps up "
                        "sends each frame at once and one that fell behind catches up B at a time" % LIVE_BATCH)
    p.add_argument("--batch-hold-ms", default="0", metavar="MS",
                   help="let a due frame wait up to MS ms for the rest of its batch: less CPU per frame for that "
                        "much latency ('auto': B-1 frame periods + 20 ms, 140 ms at B=4; default 0)")
    p.add_argument("--corpus", metavar="DIR", help="the training corpus, if it has moved since training")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from hierface.cluster.budget import hold_thread_budget
    from hierface.errors import HierfaceError
    from hierface.live.engine import LiveModel
    from hierface.web.live_app import LiveService, live_app
    from hierface.web.server import WebServer, bind_socket

    if args.token is not None and len(args.token) < 8:
        raise HierfaceError("the token is too short: use at least 8 characters")
    if args.max_sessions < 1:
        raise HierfaceError("--max-sessions must be at least 1")
    if args.threads < 1:
        raise HierfaceError("--threads must be at least 1")
    if args.batch is not None and not 1 <= args.batch <= MAX_BATCH:
        raise HierfaceError(f"--batch must be 1..{MAX_BATCH}")
    hold_ms = _batch_hold_ms(args.batch_hold_ms)
    if not args.max_lag > 0:
        raise HierfaceError("--max-lag must be a positive number of seconds")
    if args.host not in ("127.0.0.1", "localhost", "::1") and args.token is None:
        print("note: without --token only this machine may connect, whatever --host says", flush=True)
    sock = bind_socket(args.host, args.port)  # a port in use is refused before the model loads
    try:
        live = LiveModel(args.model, keyframes=args.keyframes, corpus=args.corpus)
    except BaseException:
        sock.close()
        raise
    # every stream renders in its own thread: one BLAS and one OpenCV thread each (set after the model
    # has loaded every BLAS library: a BLAS thread per core fights the streams for the cores and
    # a stream falls behind within seconds on a busy machine)
    hold_thread_budget(args.threads)
    service = LiveService(live, max_sessions=args.max_sessions, token=args.token, max_lag_s=args.max_lag,
                          batch=args.batch, hold_ms=hold_ms)
    server = WebServer(live_app(service), sock=sock)
    url = server.url + (f"?token={args.token}" if args.token else "")
    print(f"hierface live at {url} (model loaded in {live.load_seconds:.1f} s; method {live.method()}, "
          f"lookahead {20 * live.lookahead_frames(None, None)} ms)")
    print("press Ctrl-C to stop", flush=True)
    server.run()
    return 0


def _batch_hold_ms(text: str) -> float | None:
    """``--batch-hold-ms``: milliseconds 0..MAX_HOLD_MS, or ``auto`` (None: the batch's own frame periods)."""
    from hierface.errors import HierfaceError
    from hierface.live import MAX_HOLD_MS

    if str(text).strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise HierfaceError(f"--batch-hold-ms must be a number of milliseconds or 'auto', got {text!r}") from None
    if not 0 <= value <= MAX_HOLD_MS:
        raise HierfaceError(f"--batch-hold-ms must be 0..{MAX_HOLD_MS:.0f}, got {text}")
    return value
