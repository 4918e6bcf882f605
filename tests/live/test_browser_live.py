"""The live page in a real headless Chromium whose fake microphone plays read speech.

Chromium's ``--use-file-for-fake-audio-capture`` feeds ~10 s of speech (held-out sentences in the
voice the test model learned, :data:`HELD_OUT`) to ``getUserMedia``;
the page streams it to ``hierface serve``; the frames that come back are decoded, their inner-lip
opening measured with the dlib landmarker, and correlated with the energy of the audio the page
sent for the same frame (both on the stream's audio clock). A screenshot of the page is written
to the test's folder (and to ``$HIERFACE_SCREENSHOT`` when set).
"""

from __future__ import annotations

import os
import shutil
import time

import cv2
import numpy as np
import pytest

from hierface.web.live_app import LiveService, live_app, unpack_frame
from hierface.web.server import WebServer

from ..mcgurk.test_browser import ARGS, CHROMIUM, _need_browser


def _mouth_opening(jpegs: list[bytes]) -> np.ndarray:
    from hierface.hierarchy.semantics import inner_lip_opening
    from hierface.landmarks.dlib68 import DlibLandmarker

    lmk = DlibLandmarker()
    out = []
    for j in jpegs:
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        fl = lmk(img)
        out.append(float(inner_lip_opening(fl.points[None])[0]) if fl.has_face else np.nan)
    return np.array(out)


#: sentences the test model never heard, spoken in the voice it learned (the synthetic speaker's
#: espeak-ng "en-us" at 160 words per minute). With a LibriVox reader's voice instead, the received
#: mouths correlated with the energy at r = 0.30-0.34 in four runs: right at the bound, because a
#: model trained on 36 s of one synthetic voice follows another voice weakly (issue 19's subject, not
#: this test's). In the learned voice r was 0.45-0.48 in four runs.
HELD_OUT = ("Many people walk along the quiet river after lunch.",
            "Bring me the blue box from the top shelf, please.",
            "We shall meet again at nine tomorrow morning.",
            "Put white at B two now.")


def _own_voice_wav(path) -> None:
    """~10 s of :data:`HELD_OUT` with half-second pauses, 16-bit 16 kHz WAV (the fake microphone's file)."""
    import soundfile as sf
    from scipy.signal import resample_poly

    from hierface.synthspeaker import tts

    gap = np.zeros(int(0.5 * 16000), np.int16)
    parts = [gap]
    for text in HELD_OUT:
        utt = tts.synthesize(text, voice="en-us", rate=160)
        x = resample_poly(utt.audio.astype(np.float64), 16000, utt.rate)
        parts += [np.clip(np.round(x), -32768, 32767).astype(np.int16), gap]
    sf.write(str(path), np.concatenate(parts), 16000, subtype="PCM_16")


def test_talking_into_the_page_moves_the_mouth_with_the_speech(live_model, tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    wav = tmp_path / "speech.wav"
    _own_voice_wav(wav)
    server = WebServer(live_app(LiveService(live_model, max_lag_s=300)), port=0)  # a busy test host is slow
    server.start_thread()
    frames: dict[int, tuple[float, bytes]] = {}
    sent: list[bytes] = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
                a for a in ARGS if a != "--mute-audio"] + [
                "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
                f"--use-file-for-fake-audio-capture={wav}", "--autoplay-policy=no-user-gesture-required"])
            try:
                page = browser.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))

                def on_ws(ws) -> None:
                    def rx(payload) -> None:
                        if isinstance(payload, bytes):
                            i, t, jpeg = unpack_frame(payload)
                            frames[i] = (t, jpeg)

                    def tx(payload) -> None:
                        if isinstance(payload, bytes):
                            sent.append(payload)

                    ws.on("framereceived", rx)
                    ws.on("framesent", tx)

                page.on("websocket", on_ws)
                # the SAM: with the regressor fitted on this 36-s synthetic corpus the received mouths
                # correlated with the speech energy at only r = 0.13 (at 120 ms lookahead); the SAM's ~0.5
                page.goto(server.url + "?method=sam")
                page.wait_for_selector("body[data-info='1']", state="attached")
                page.click("#talk")
                page.wait_for_selector("body[data-state='talking']", state="attached", timeout=10000)
                t0 = time.monotonic()
                while len(frames) < 250 and time.monotonic() - t0 < 60:  # 10 s of speech, less on a busy host
                    page.wait_for_timeout(250)
                page.wait_for_function("Number(document.body.dataset.frame || -1) > 50", timeout=10000)
                shot = tmp_path / "live_page.png"
                page.screenshot(path=str(shot))
                if os.environ.get("HIERFACE_SCREENSHOT"):
                    shutil.copy(shot, os.environ["HIERFACE_SCREENSHOT"])
                assert not errors, errors
                assert page.get_attribute("body", "data-state") == "talking"
                assert page.get_attribute("body", "data-ready") == "1"
                # typed text: espeak-ng speech through POST /say, streamed like a file
                page.click("#stop")
                page.fill("#say-text", "Hello, I am a talking head.")
                page.click("#say")
                page.wait_for_selector("body[data-mode='file']", state="attached", timeout=20000)
                n_before = len(frames)
                page.wait_for_timeout(2000)
                assert len(frames) > n_before and not errors, errors
            finally:
                browser.close()
    finally:
        server.shutdown()
        server.server_close()
    assert len(frames) >= 100, len(frames)  # at least 4 s of talking
    idx = sorted(frames)[:250]  # the talking part
    assert idx == list(range(len(idx)))
    pcm = np.frombuffer(b"".join(sent), "<i2").astype(np.float64) / 32768
    fps = 25
    per = 16000 // fps
    n = min(len(idx), len(pcm) // per)
    energy = np.array([np.sqrt(np.mean(pcm[i * per:(i + 1) * per] ** 2)) for i in range(n)])
    assert energy.max() > 0.02, "the fake microphone sent no speech"
    opening = _mouth_opening([frames[i][1] for i in idx[:n]])
    ok = np.isfinite(opening)
    assert ok.mean() > 0.9
    log_e = np.log(energy[ok] + 1e-4)
    r = float(np.corrcoef(opening[ok], log_e)[0, 1])
    print(f"browser: {len(frames)} frames, mouth opening vs log energy r = {r:.2f}")
    assert r > 0.3, f"mouth opening and speech energy correlate only r = {r:.2f}"
