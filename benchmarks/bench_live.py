"""Live serving: latency, frames per second, late/dropped frames, A/V drift and server memory.

Usage (from a fresh clone after ``make install``)::

    .venv/bin/python benchmarks/bench_live.py --model MODEL [--seconds 120] [--sessions 1] \\
        [--lookahead-ms 120] [--json benchmarks/results/live.json]

Starts ``hierface serve MODEL`` as a child process on a free port, then streams real read speech
(the LibriVox sentences of ``../shared/data/speech/librivox``, looped) at real-time pace in 20 ms
PCM chunks over ``--sessions`` WebSockets at once, and timestamps every frame that comes back.
Per session:

* ``latency_ms`` -- for each frame, its arrival minus the arrival of the audio chunk that
  completes its own audio plus the lookahead (the server cannot start it sooner): processing
  latency, lookahead excluded; median and 95th percentile;
* ``chunk_latency_ms`` -- the issue's form: for each chunk, the arrival of the first frame showing
  its last sample minus the chunk's arrival minus the lookahead (adds the wait for the rest of
  the frame, up to one frame period);
* ``fps`` -- frames received per second between the first and the last, and the lowest rate over
  any 10-s window;
* ``dropped`` -- frame indices never received; ``late`` -- frames arriving after their display
  time for a client that plays the audio ``lookahead + 200 ms`` late (the page's buffer);
* ``av_offset_ms`` -- frame arrival minus the wall-clock time its audio was sent, median over
  the first and the last 10 s; ``drift_ms`` is their difference;
* ``server_cpu`` -- the server's CPU time per frame and cores used (what the stream costs,
  independent of what else runs on the machine; ``load_average`` says how busy it was);
* ``animate`` (``--animate-repeats N``) -- ``POST /animate`` of 8 s of speech at 25 fps with the
  model loaded: seconds of each request (the first also prepares the endpoint's renderer, which the
  later ones reuse), the median over all but the first and times real time, and the server's CPU
  seconds per request (what the request costs whatever else the machine runs; on 2 cores a request
  can take no less than half its CPU time);
* ``rss_mb`` -- the server's resident memory before the streams, 10 s into them (after each
  stream's one-off allocations: renderer, background frames) and at their end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_visual_speech import _commit, _cpu as cpu_name  # noqa: E402
SPEECH = ROOT.parent / "shared" / "data" / "speech" / "librivox"
RATE, CHUNK = 16000, 320


def emit(out: dict, path: str | None) -> None:
    """Print a result and, with ``path``, write it as JSON."""
    print(json.dumps(out, indent=2))
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(out, indent=2) + "\n")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, seconds."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def speech_pcm(seconds: float) -> np.ndarray:
    """LibriVox sentences, looped to ``seconds``, as int16 at 16 kHz."""
    parts = []
    for wav in sorted(SPEECH.glob("*.wav")):
        x, sr = sf.read(wav, dtype="float32")
        if sr != RATE:
            raise SystemExit(f"{wav}: expected 16 kHz")
        parts.append(x)
    if not parts:
        raise SystemExit(f"no speech in {SPEECH}")
    one = np.concatenate(parts)
    n = int(seconds * RATE)
    x = np.resize(one, n)
    return np.clip(np.round(x * 32767), -32768, 32767).astype("<i2")


def time_animate(port: int, repeats: int, *, pid: int, seconds: float = 8.0) -> dict:
    """POST /animate with ``seconds`` of LibriVox speech (a WAV), ``repeats`` times (server ``pid``)."""
    import io
    import urllib.request

    pcm = speech_pcm(seconds)
    buf = io.BytesIO()
    sf.write(buf, pcm, RATE, format="WAV", subtype="PCM_16")
    times, cpu = [], []
    for _ in range(repeats):
        c = cpu_seconds(pid)
        t = time.perf_counter()
        req = urllib.request.Request(f"http://127.0.0.1:{port}/animate?fps=25", data=buf.getvalue(),
                                     headers={"Content-Type": "audio/wav"})
        with urllib.request.urlopen(req, timeout=600) as r:
            mp4 = r.read()
        times.append(time.perf_counter() - t)
        cpu.append(cpu_seconds(pid) - c)
    warm = times[1:] or times
    med = statistics.median(warm)
    cpu_med = statistics.median(cpu[1:] or cpu)
    return {"audio_s": seconds, "fps": 25, "seconds": [round(x, 2) for x in times],
            "server_cpu_s": [round(x, 2) for x in cpu], "first_s": round(times[0], 2),
            "median_s": round(med, 2), "x_real_time": round(seconds / med, 2),
            "median_server_cpu_s": round(cpu_med, 2), "x_real_time_per_cpu_s": round(seconds / cpu_med, 2),
            "mp4_bytes": len(mp4)}


async def run_session(url: str, pcm: np.ndarray, *, lookahead_ms: float | None, t_start: float) -> dict:
    import websockets

    start = {"type": "start", "sample_rate": RATE, "channels": 1, "format": "pcm_s16le"}
    if lookahead_ms is not None:
        start["lookahead_ms"] = lookahead_ms
    frames: list[tuple[int, float, float]] = []  # index, audio time, arrival
    sent: list[float] = []
    info: dict = {}
    async with websockets.connect(url, max_size=1 << 22) as ws:
        await ws.send(json.dumps(start))
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            return {"refused": ready}
        info["ready"] = ready

        async def receive() -> None:
            try:
                await _receive_all()
            except websockets.ConnectionClosed as exc:
                info["closed"] = f"{exc.rcvd.code if exc.rcvd else '?'} {exc.rcvd.reason if exc.rcvd else ''}"

        async def _receive_all() -> None:
            async for msg in ws:
                now = time.perf_counter()
                if isinstance(msg, bytes):
                    idx = int.from_bytes(msg[4:8], "little")
                    t = float(np.frombuffer(msg[8:16], "<f8")[0])
                    frames.append((idx, t, now))
                else:
                    m = json.loads(msg)
                    if m["type"] == "end":
                        info["end"] = m
                        return

        rx = asyncio.create_task(receive())
        t0 = max(time.perf_counter(), t_start)
        try:
            for k in range(0, len(pcm) // CHUNK):
                due = t0 + (k + 1) * CHUNK / RATE  # a chunk is sent when its last sample has "happened"
                delay = due - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                await ws.send(pcm[k * CHUNK:(k + 1) * CHUNK].tobytes())
                sent.append(time.perf_counter())
            await ws.send(json.dumps({"type": "end"}))
        except websockets.ConnectionClosed:
            pass
        try:
            await asyncio.wait_for(rx, 60)
        except asyncio.TimeoutError:
            info["closed"] = "the client stopped waiting 60 s after the end of its audio"
    return {"frames": frames, "sent": sent, "t0": t0, **info}


def summarise(res: dict, *, seconds: float) -> dict:
    if "refused" in res:
        return {"refused": res["refused"]}
    if not res["frames"]:
        return {"closed": res.get("closed"), "frames": 0}
    fps = res["ready"]["fps"]
    L = res["ready"]["lookahead_ms"] / 1000
    frames = sorted(res["frames"])
    sent = np.asarray(res["sent"])
    n_chunks = len(sent)
    idx = np.array([f[0] for f in frames])
    arrival = np.array([f[2] for f in frames])
    ts = np.array([f[1] for f in frames])
    expected = int(round(n_chunks * CHUNK / RATE * fps))
    # processing latency: the chunk holding the last sample frame i needs (its own audio + lookahead)
    need = np.minimum(np.ceil(((idx + 1) / fps + L) * RATE / CHUNK).astype(int) - 1, n_chunks - 1)
    full = need < n_chunks - 1  # frames at the very end wait for the final flush instead
    lat = (arrival - sent[need])[full] * 1000
    # the form: chunk -> first frame showing its last sample, minus the lookahead
    first_frame = {}
    for i, a in zip(idx, arrival):
        first_frame.setdefault(int(i), a)
    chunk_lat = []
    for c in range(n_chunks):
        i = int(((c + 1) * CHUNK - 1) / RATE * fps)
        if i in first_frame and (i + 1) / fps + L < n_chunks * CHUNK / RATE - 0.1:
            chunk_lat.append((first_frame[i] - sent[c] - L) * 1000)
    t0 = res["t0"]
    offset = (arrival - (t0 + ts)) * 1000  # arrival minus when the frame's audio began, wall clock
    first, last = ts < 10, ts > ts.max() - 10
    deadline = t0 + ts + L + 0.2 + 1 / fps  # the page shows frame i while its audio plays
    wins = [np.sum((arrival >= t) & (arrival < t + 10)) / 10 for t in np.arange(arrival[0], arrival[-1] - 10, 1.0)]
    return {
        "fps_out": fps, "lookahead_ms": res["ready"]["lookahead_ms"], "method": res["ready"]["method"],
        "batch": res["ready"].get("batch"), "batches": res.get("end", {}).get("batches"),
        "frames": len(frames), "expected_frames": expected,
        "dropped": int(expected - len(set(idx.tolist()) & set(range(expected)))),
        "late": int(np.sum(arrival > deadline)),
        "fps": round((len(frames) - 1) / max(arrival.max() - arrival.min(), 1e-9), 3),
        "fps_min_10s": round(float(min(wins)), 2) if wins else None,
        "latency_ms": {"median": round(float(np.median(lat)), 1), "p95": round(float(np.percentile(lat, 95)), 1),
                       "max": round(float(np.max(lat)), 1)},
        "chunk_latency_ms": {"median": round(float(np.median(chunk_lat)), 1),
                             "p95": round(float(np.percentile(chunk_lat, 95)), 1)},
        "av_offset_ms": {"first_10s": round(float(np.median(offset[first])), 1),
                         "last_10s": round(float(np.median(offset[last])), 1)},
        "drift_ms": round(float(np.median(offset[last]) - np.median(offset[first])), 1),
        "streamed_s": round(n_chunks * CHUNK / RATE, 2), "closed": res.get("closed"),
    }


async def bench(url: str, pcm: np.ndarray, *, sessions: int, lookahead_ms: float | None,
                pid: int) -> tuple[list[dict], list[tuple[float, float]]]:
    t_start = time.perf_counter() + 0.5
    rss: list[tuple[float, float]] = []

    async def sample() -> None:
        while True:
            rss.append((time.perf_counter() - t_start, rss_mb(pid)))
            await asyncio.sleep(1.0)

    sampler = asyncio.create_task(sample())
    res = await asyncio.gather(*[run_session(url, pcm, lookahead_ms=lookahead_ms, t_start=t_start + 0.01 * k)
                                 for k in range(sessions)])
    sampler.cancel()
    return res, rss


def parse_batch(token: str) -> tuple[int, str | None]:
    """``B`` or ``B:HOLD`` of ``--batches``: the server's ``--batch`` and ``--batch-hold-ms`` (or None)."""
    b, _, hold = token.partition(":")
    try:
        return int(b), (hold or None)
    except ValueError:
        raise SystemExit(f"--batches: {token!r} is not B or B:HOLD_MS") from None


def measure(args, batch: int | None, hold: str | None = None) -> dict:
    """Start ``hierface serve`` (``--batch batch``, ``--batch-hold-ms hold``; None: the server's defaults),
    measure, stop it."""
    port = free_port()
    exe = Path(sys.executable).with_name("hierface")
    log = tempfile.NamedTemporaryFile("w+", prefix="bench_live_", suffix=".log")
    cmd = [str(exe), "-q", "serve", args.model, "--port", str(port), "--max-sessions", str(args.max_sessions),
           "--max-lag", str(args.max_lag)]
    if args.server_threads is not None:
        cmd += ["--threads", str(args.server_threads)]
    if batch is not None:
        cmd += ["--batch", str(batch)]
    if hold is not None:
        cmd += ["--batch-hold-ms", hold]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        t_end = time.monotonic() + 300
        while "hierface live at" not in Path(log.name).read_text():
            if proc.poll() is not None or time.monotonic() > t_end:
                raise SystemExit("the server did not start:\n" + Path(log.name).read_text())
            time.sleep(0.2)
        print(Path(log.name).read_text().strip(), f"(batch {batch if batch is not None else 'default'}, "
              f"hold {hold if hold is not None else 'default'})", flush=True)
        time.sleep(0.5)
        animate = time_animate(port, args.animate_repeats, pid=proc.pid) if args.animate_repeats else None
        if not args.streams:
            return {"model": args.model, "batch": batch, "animate": animate, "cpu": cpu_name(),
                    "date": time.strftime("%Y-%m-%d %H:%M"), "commit": _commit(),
                    "load_average": Path("/proc/loadavg").read_text().split()[:3]}
        load0 = Path("/proc/loadavg").read_text().split()[:3]
        rss0 = rss_mb(proc.pid)
        cpu0 = cpu_seconds(proc.pid)
        pcm = speech_pcm(args.seconds)
        results, rss = asyncio.run(bench(f"ws://127.0.0.1:{port}/ws", pcm, sessions=args.sessions,
                                         lookahead_ms=args.lookahead_ms, pid=proc.pid))
        rss1 = rss[-1][1]
        cpu1 = cpu_seconds(proc.pid)
        warm = [r for t, r in rss if t >= 10.0]  # after the streams' one-off allocations
        rss10 = warm[0] if warm else float("nan")
    finally:
        proc.terminate()
        proc.wait(20)
    out = {"model": args.model, "seconds": args.seconds, "sessions": args.sessions, "cpu": cpu_name(),
           "server_threads": args.server_threads, "batch": batch, "batch_hold_ms": hold,
           "date": time.strftime("%Y-%m-%d"), "time": time.strftime("%H:%M"),
           "rss_mb": {"start": round(rss0, 1), "at_10s": round(rss10, 1), "end": round(rss1, 1),
                      "growth": round(rss1 - rss0, 1), "growth_after_10s": round(rss1 - rss10, 1)},
           "per_session": [summarise(r, seconds=args.seconds) for r in results]}
    out["commit"] = _commit()
    out["animate"] = animate
    n_frames = sum(p.get("frames", 0) for p in out["per_session"])
    streamed = max((p.get("streamed_s", 0) for p in out["per_session"]), default=0)
    out["server_cpu"] = {"seconds": round(cpu1 - cpu0, 2), "ms_per_frame": round(1000 * (cpu1 - cpu0) / max(n_frames, 1), 2),
                         "cores_used": round((cpu1 - cpu0) / max(streamed, 1e-9), 3)}
    out["load_average_start"] = load0
    out["load_average"] = Path("/proc/loadavg").read_text().split()[:3]
    return out


def brief(run: dict) -> dict:
    """The figures of one run that a batch comparison sets side by side."""
    per = [{k: p.get(k) for k in ("latency_ms", "fps", "fps_min_10s", "dropped", "late", "drift_ms", "closed",
                                  "batches")}
           for p in run.get("per_session", [])]
    return {"batch": run.get("batch"), "batch_hold_ms": run.get("batch_hold_ms"), "time": run.get("time"),
            "server_cpu_ms_per_frame": run["server_cpu"]["ms_per_frame"],
            "cores_used": run["server_cpu"]["cores_used"], "rss_growth_after_10s_mb": run["rss_mb"]["growth_after_10s"],
            "load_average": [run["load_average_start"], run["load_average"]], "per_session": per}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--sessions", type=int, default=1)
    ap.add_argument("--max-sessions", type=int, default=2)
    ap.add_argument("--lookahead-ms", type=float)
    ap.add_argument("--max-lag", type=float, default=2.0, help="the server's --max-lag (s)")
    ap.add_argument("--server-threads", type=int, metavar="N",
                    help="the server's --threads (BLAS/OpenCV threads per stream; default: the server's own, 1)")
    ap.add_argument("--batches", metavar="B,...",
                    help="measure once per value of the server's --batch, in this order, one server each (e.g. "
                         "1,3,1,3: batch 1 against 3, interleaved; B:MS also sets --batch-hold-ms, e.g. 4:auto); "
                         "the JSON's figures are the last run's, "
                         "'batch_runs' has every run side by side. Default: one run, the server's default batch")
    ap.add_argument("--animate-repeats", type=int, default=0, metavar="N",
                    help="first time POST /animate on 8 s of speech N times (median of all but the first, x real time, "
                         "server CPU); 0 skips it")
    ap.add_argument("--streams", action=argparse.BooleanOptionalAction, default=True,
                    help="run the streaming part (default yes)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    batches = [parse_batch(b) for b in args.batches.split(",")] if args.batches else [(None, None)]
    runs = []
    for k, (b, hold) in enumerate(batches):
        runs.append(measure(args, b, hold))
        if k < len(batches) - 1:
            args.animate_repeats = 0  # (POST /animate does not batch: timed once, with the first server)
    out = dict(runs[-1])
    if runs[0].get("animate") and not out.get("animate"):
        out["animate"] = runs[0]["animate"]
    if len(runs) > 1 and args.streams:
        out["batch_runs"] = [brief(r) for r in runs]
    emit(out, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
