"""Simulated McGurk experiment: scripted participants run the real web experiment in headless Chromium.

    python benchmarks/mcgurk_simulate.py STIMDIR --tuples FILE --db OUT.sqlite [--participants 20]

Each simulated participant has its own McGurk propensity; the probability of a McGurk answer
depends on video type and size (planted: real 45/70/75 %, synthetic 35/40/42 % for small/medium/
large, like the thesis's Fig. 12.4 pattern), plus a per-participant offset (s.d. 0.1). McGurk
answers are drawn from the tuple's expected-McGurk words (10 % from Any-only McGurk words),
audio answers from its accepted-audio words, 3 % are unlisted words. Clips play at --rate x
speed to keep the run short. Prints the planted and the per-cell observed McGurk rates.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import threading
import time

import numpy as np

from hierface.mcgurk.server import make_server
from hierface.mcgurk.tuples import load_tuples

P_MCGURK = {"real": [0.45, 0.70, 0.75], "synthetic": [0.35, 0.40, 0.42]}
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-background-networking",
        "--mute-audio"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stimdir")
    ap.add_argument("--tuples", required=True)
    ap.add_argument("--db", required=True)
    ap.add_argument("--participants", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2005)
    ap.add_argument("--rate", type=float, default=8.0, help="playback speed (default 8x)")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    tuples = load_tuples(args.tuples).by_id()
    rng = np.random.default_rng(args.seed)
    srv = make_server(args.stimdir, args.db, port=0, admin_token="simulation-token")
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    sizes = sorted({r[5] for r in srv.store.trials}, key=lambda s: int(s.split("x")[0]) * int(s.split("x")[1]))
    t0 = time.time()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS, headless=True)
            for p in range(args.participants):
                offset = rng.normal(0, 0.1)
                ctx = browser.new_context()
                ctx.add_init_script("(() => { const play = HTMLMediaElement.prototype.play;"
                                    " HTMLMediaElement.prototype.play = function () {"
                                    f" this.playbackRate = {args.rate}; return play.call(this); }}; }})()")
                page = ctx.new_page()
                page.goto(srv.url)
                page.click("#start")
                page.wait_for_selector("body[data-step='example-0']", state="attached")
                pid = page.text_content("#code")
                conn = sqlite3.connect(args.db)
                order = json.loads(conn.execute("SELECT trial_order FROM participants WHERE id=?",
                                                (pid,)).fetchone()[0])
                stim = {r[0]: r[1:] for r in conn.execute("SELECT id, tuple_id, type, size FROM stimuli")}
                conn.close()
                replayed = False
                while True:
                    step = page.get_attribute("body", "data-step")
                    if step == "questions":
                        break
                    phase, pos = step.split("-")
                    page.click("#play")
                    page.wait_for_selector("#answer:not([disabled])", timeout=20000)
                    if rng.random() < 0.03:
                        replayed = True
                        page.click("#play")
                        page.wait_for_selector("#answer:not([disabled])", timeout=20000)
                        page.wait_for_selector("#play:not([disabled])", timeout=20000)
                    if phase == "example":
                        text = "bee"
                    else:
                        tid, typ, size = stim[order[int(pos)]]
                        t = tuples[tid]
                        pm = np.clip(P_MCGURK[typ][sizes.index(size)] + offset, 0.02, 0.98)
                        u = rng.random()
                        if u < 0.03:
                            text = str(rng.choice(["dunno", "tree", "me", "ghee"]))
                        elif rng.random() < pm:
                            extra = [w for w in t.any_mcgurk if w not in t.expected_mcgurk]
                            pool = extra if (extra and rng.random() < 0.1) else list(t.expected_mcgurk)
                            text = str(rng.choice(pool))
                        else:
                            text = str(rng.choice(list(t.any_audio)))
                    page.fill("#answer", text)
                    page.click("#submit")
                    page.wait_for_selector(f'body:not([data-step="{step}"])', state="attached", timeout=10000)
                page.check("#q1-yes" if rng.random() < 0.8 else "#q1-no")
                page.check("#q2-yes" if rng.random() < 0.05 else "#q2-no")
                page.check("#q3-yes" if replayed else "#q3-no")
                if rng.random() < 0.3:
                    page.fill("#q1-comment", "the sound did not always match the lips")
                page.click("#finish")
                page.wait_for_selector("#done:not([hidden])")
                ctx.close()
                print(f"participant {p + 1}/{args.participants} done ({time.time() - t0:.0f} s)", flush=True)
            browser.close()
    finally:
        srv.shutdown()
        srv.server_close()
    print("planted P(McGurk):", json.dumps(P_MCGURK), "sizes", sizes)
    print(f"total {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
