"""``hierface serve``'s app through starlette's TestClient: the stream, its refusals, /animate, /say."""

from __future__ import annotations

import io
import json
import time

import av
import cv2
import numpy as np
import pytest
import soundfile as sf
from numpy.testing import assert_allclose
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from hierface.live.offline import live_mouth_track
from hierface.web.live_app import LiveService, live_app, unpack_frame

START = {"type": "start", "sample_rate": 16000, "channels": 1, "format": "pcm_s16le"}


def _client(live_model, **kw):
    service = LiveService(live_model, max_sessions=kw.pop("max_sessions", 2), token=kw.pop("token", None))
    return TestClient(live_app(service), **kw), service


def _run_stream(ws, pcm, *, chunk=320, start=None):
    ws.send_text(json.dumps(start or START))
    ready = json.loads(ws.receive_text())
    assert ready["type"] == "ready"
    for i in range(0, len(pcm), chunk):
        ws.send_bytes(pcm[i:i + chunk].tobytes())
    ws.send_text(json.dumps({"type": "end"}))
    frames, params, statuses = [], {}, []
    while True:
        msg = ws.receive()
        if msg["type"] == "websocket.close":
            break
        if msg.get("bytes") is not None:
            frames.append(unpack_frame(msg["bytes"]))
            continue
        m = json.loads(msg["text"])
        if m["type"] == "params":
            params[m["index"]] = np.array(m["rows"])
        elif m["type"] == "status":
            statuses.append(m)
        elif m["type"] == "end":
            end = m
    return ready, frames, params, end


@pytest.mark.parametrize("method,lookahead_ms", [("regress", None), ("regress", 40), ("sam", None)])
def test_streaming_a_recording_gives_the_offline_mouth_track(live_model, speech_clip, method, lookahead_ms):
    pcm, audio = speech_clip
    client, service = _client(live_model)
    start = {**START, "params": True, "method": method}
    if lookahead_ms is not None:
        start["lookahead_ms"] = lookahead_ms
    with client, client.websocket_connect("/ws") as ws:
        ready, frames, params, end = _run_stream(ws, pcm, chunk=333, start=start)
    n50 = round(len(pcm) / 320)
    pred = live_model.predictor(method)
    want_ms = lookahead_ms if lookahead_ms is not None else 20 * min(pred.future, 6)
    assert ready["method"] == method and ready["fps"] == 25 and ready["lookahead_ms"] == want_ms
    assert len(frames) == end["frames"] == (n50 + 1) // 2
    assert [f[0] for f in frames] == list(range(len(frames)))
    assert_allclose([f[1] for f in frames], np.arange(len(frames)) / 25)
    img = cv2.imdecode(np.frombuffer(frames[5][2], np.uint8), cv2.IMREAD_COLOR)
    w, h = live_model.model.manifest["corpus"]["frame_size"]
    assert img.shape == (h, w, 3)
    streamed = np.concatenate([params[i] for i in range(len(frames))])
    offline = live_mouth_track(live_model, audio, 16000, method=method, lookahead=ready["lookahead_ms"] // 20)
    assert streamed.shape == offline.shape == (n50, live_model.model.node_model(live_model.node).appearance.n_components)
    assert_allclose(streamed, offline, rtol=0, atol=1e-12)
    assert np.std(offline[:, 0]) > 0.1 * live_model.sds[live_model.node][0]  # the mouth moves
    assert not service.sessions


def test_frames_follow_the_audio_as_it_arrives(live_model, speech_clip):
    pcm, _ = speech_clip
    client, _ = _client(live_model)
    with client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps({**START, "lookahead_ms": 40, "method": "sam"}))
        assert json.loads(ws.receive_text())["lookahead_ms"] == 20  # SAM + median: one frame of future
        ws.send_bytes(pcm[:320 * 20].tobytes())  # 0.4 s: 20 speech frames, 19 emitted, 9 video frames
        got = []
        while len(got) < 9:
            msg = ws.receive()
            if msg.get("bytes") is not None:
                got.append(unpack_frame(msg["bytes"])[0])
        assert got == list(range(9))


def test_refusals_close_with_a_code_and_reason(live_model):
    client, service = _client(live_model)
    cases = [
        (lambda ws: ws.send_bytes(b"\x00\x00"), 1003, "start message"),
        (lambda ws: ws.send_text("{not json"), 1007, "not valid JSON"),
        (lambda ws: ws.send_text(json.dumps({**START, "sample_rate": 44100})), 1003, "16000"),
        (lambda ws: ws.send_text(json.dumps({**START, "colour": "red"})), 1008, "unknown start field"),
        (lambda ws: ws.send_text(json.dumps({**START, "method": "hmcm"})), 1008, "cannot run live"),
        (lambda ws: ws.send_text(json.dumps({**START, "lookahead_ms": -5})), 1008, "lookahead_ms"),
    ]
    with client:
        for send, code, reason in cases:
            with client.websocket_connect("/ws") as ws:
                send(ws)
                with pytest.raises(WebSocketDisconnect) as exc:
                    while True:
                        ws.receive_text()
                assert exc.value.code == code and reason in exc.value.reason, (code, exc.value.reason)
        after_start = [
            (lambda ws: ws.send_bytes(b"\x00" * 3), 1007, "16-bit"),
            (lambda ws: ws.send_bytes(b"\x00" * 70000), 1009, "too big"),
            (lambda ws: ws.send_text(json.dumps({"type": "dance"})), 1008, "unknown message type"),
            (lambda ws: ws.send_text("[1, 2"), 1007, "JSON"),
        ]
        for send, code, reason in after_start:
            with client.websocket_connect("/ws") as ws:
                ws.send_text(json.dumps(START))
                assert json.loads(ws.receive_text())["type"] == "ready"
                send(ws)
                with pytest.raises(WebSocketDisconnect) as exc:
                    while True:
                        msg = ws.receive()  # frames or status may come first
                        if msg["type"] == "websocket.close":
                            raise WebSocketDisconnect(msg["code"], msg.get("reason", ""))
                assert exc.value.code == code and reason in exc.value.reason, (code, exc.value.reason)
    assert not service.sessions


def _close_of(client, path="/ws"):
    with client.websocket_connect(path) as ws:
        with pytest.raises(WebSocketDisconnect) as exc:
            while True:
                ws.receive_text()
    return exc.value


def test_only_localhost_without_a_token(live_model):
    client, _ = _client(live_model, client=("192.168.1.20", 40000))
    with client:
        assert client.get("/").status_code == 403
        assert client.get("/info").status_code == 403
        e = _close_of(client)
        assert e.code == 1008 and "--token" in e.reason
    local, _ = _client(live_model)
    with local:
        r = local.get("/")
        assert r.status_code == 200 and b"hierface live" in r.content
        assert "default-src 'self'" in r.headers["content-security-policy"]


def test_token_is_required_and_checked(live_model):
    client, _ = _client(live_model, token="tok-12345678", client=("10.0.0.7", 40000))
    with client:
        assert client.get("/info").status_code == 401
        assert client.get("/info?token=wrong").status_code == 403
        assert client.get("/info?token=tok-12345678").status_code == 200
        assert _close_of(client).code == 1008
        e = _close_of(client, "/ws?token=nope")
        assert e.code == 1008 and "wrong token" in e.reason
        with client.websocket_connect("/ws?token=tok-12345678") as ws:
            ws.send_text(json.dumps(START))
            assert json.loads(ws.receive_text())["type"] == "ready"


def test_busy_server_says_so_and_a_dropped_client_frees_its_session(live_model, speech_clip):
    pcm, _ = speech_clip
    client, service = _client(live_model, max_sessions=1)
    with client:
        with client.websocket_connect("/ws") as ws1:
            ws1.send_text(json.dumps(START))
            assert json.loads(ws1.receive_text())["type"] == "ready"
            ws1.send_bytes(pcm[:16000].tobytes())  # mid-utterance
            with client.websocket_connect("/ws") as ws2:
                msg = json.loads(ws2.receive_text())
                assert msg["type"] == "busy" and "server busy" in msg["message"]
                with pytest.raises(WebSocketDisconnect) as exc:
                    ws2.receive_text()
                assert exc.value.code == 1013 and exc.value.reason == "server busy"
        # ws1 went away without "end": its session is gone and its worker has stopped
        t0 = time.monotonic()
        while service.sessions and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert not service.sessions
        with client.websocket_connect("/ws") as ws3:
            ws3.send_text(json.dumps(START))
            assert json.loads(ws3.receive_text())["type"] == "ready"


def test_behaviour_messages(live_model):
    client, _ = _client(live_model)
    with client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps(START))
        ws.receive_text()
        ws.send_text(json.dumps({"type": "behaviour", "name": "yodel"}))
        msg = json.loads(ws.receive_text())
        assert msg["type"] == "error" and "yodel" in msg["message"]


def test_post_animate_returns_an_mp4(live_model, speech_clip):
    pcm, audio = speech_clip
    buf = io.BytesIO()
    sf.write(buf, audio, 16000, format="WAV", subtype="PCM_16")
    client, _ = _client(live_model)
    with client:
        r = client.post("/animate?fps=25", content=buf.getvalue(), headers={"Content-Type": "audio/wav"})
        assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"
        with av.open(io.BytesIO(r.content)) as c:
            n = sum(1 for _ in c.decode(video=0))
        assert abs(n - len(audio) / 16000 * 25) <= 2
        assert client.post("/animate", content=b"").status_code == 400
        bad = client.post("/animate", content=b"not audio at all" * 10)
        assert bad.status_code == 400 and "error" in bad.json()
        assert client.post("/animate?fps=30", content=buf.getvalue()).status_code == 400


def _decoded(mp4: bytes) -> np.ndarray:
    with av.open(io.BytesIO(mp4)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def test_post_animate_keeps_its_renderer_and_renders_as_a_fresh_one(live_model, speech_clip, tmp_path):
    from hierface.live.offline import animate_live

    _, audio = speech_clip
    buf = io.BytesIO()
    sf.write(buf, audio, 16000, format="WAV", subtype="PCM_16")
    wav = buf.getvalue()
    client, service = _client(live_model)
    with client:
        first = client.post("/animate?fps=25", content=wav)
        again = client.post("/animate?fps=25", content=wav)
    assert first.status_code == again.status_code == 200
    assert list(service._renderers) == [(25, "corpus")]  # made once, used twice
    kept = service._renderers[(25, "corpus")]
    assert service.batch_renderer(50, "none").rec is kept.rec  # one reconstructor for every renderer
    # what a renderer made for this request alone gives (the same audio, as the endpoint reads it)
    from hierface.speech.audio import load_speech

    src = tmp_path / "speech.wav"
    src.write_bytes(wav)
    samples, rate = load_speech(src)
    animate_live(live_model, samples, rate, tmp_path / "fresh.mp4", fps=25)
    a, b, fresh = _decoded(first.content), _decoded(again.content), _decoded((tmp_path / "fresh.mp4").read_bytes())
    assert a.shape == fresh.shape and len(a) > 50
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, fresh)


def test_say_returns_speech(live_model):
    client, _ = _client(live_model)
    with client:
        r = client.post("/say", json={"text": "hello there"})
        assert r.status_code == 200
        x, sr = sf.read(io.BytesIO(r.content))
        assert sr == 16000 and len(x) > 8000 and np.abs(x).max() > 0.05
        assert client.post("/say", json={"text": ""}).status_code == 400
        assert client.post("/say", json={"text": "x" * 600}).status_code == 400
        info = client.get("/info").json()
        assert info["method"] == "regress" and info["methods"] == ["sam", "regress"] and info["max_sessions"] == 2
