"""The whole experiment in a real headless Chromium: several scripted participants, then `analyse`.

Each simulated participant answers from a plan: in every (video type, size) cell it gives the
McGurk word for the first k tuples and the audio word for the rest, with k larger for real videos
than for synthetic ones. The analysis must recover exactly the planted counts.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import threading

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.mcgurk.analyse import analyse
from hierface.mcgurk.server import make_server
from hierface.mcgurk.stats import rm_anova_2way

from . import make_fake_stimdir

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-background-networking",
        "--mute-audio"]
TOKEN = "browser-test-token"

# planted McGurk counts (of 3 tuples) per participant, [type][size]: real ~73 %, synthetic ~40 %
PLAN = np.array([
    [[2, 3], [1, 1]],
    [[2, 2], [0, 1]],
    [[3, 3], [1, 2]],
    [[1, 2], [2, 1]],
    [[2, 3], [1, 1]],
])
TYPES = ["real", "synthetic"]
SIZES = ["32x24", "64x48"]


def _need_browser():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("CI is set but playwright is not installed (pip install playwright==1.65.3)")
        pytest.skip("playwright is not installed (pip install playwright==1.65.3)")
    if not os.path.exists(CHROMIUM):
        if os.environ.get("CI"):
            pytest.fail("CI is set but chromium is missing (apt-get install -y chromium)")
        pytest.skip("chromium is not installed (apt-get install -y chromium) and CI is unset")


def _answer_for(tuples, stim_row, plan_p):
    """The planned response to one trial: McGurk for the first k tuples of the cell, else audio."""
    tid, typ, size = stim_row
    ids = [t.id for t in tuples.tuples]
    k = plan_p[TYPES.index(typ)][SIZES.index(size)]
    t = tuples.by_id()[tid]
    if ids.index(tid) < k:
        return t.any_mcgurk[-1].upper() + " "  # a listed spelling, oddly typed
    return t.audio.capitalize()


def _run_trials(page, db, pid, tuples, plan_p, *, stop_after=None):
    """Answer trials in the page until the questions (or ``stop_after`` trials) are reached."""
    conn = sqlite3.connect(db)
    order = json.loads(conn.execute("SELECT trial_order FROM participants WHERE id=?", (pid,)).fetchone()[0])
    stim = {r[0]: r[1:] for r in conn.execute("SELECT id, tuple_id, type, size FROM stimuli")}
    conn.close()
    done = 0
    while True:
        step = page.get_attribute("body", "data-step")
        if step == "questions" or (stop_after is not None and done >= stop_after):
            return
        phase, pos = step.split("-")
        page.click("#play")
        page.wait_for_selector("#answer:not([disabled])", timeout=15000)
        v = page.evaluate("(() => { const v = document.getElementById('video');"
                          " return [v.error === null, v.videoWidth, v.currentTime > 0]; })()")
        assert v[0] and v[1] > 0 and v[2], f"the browser did not play clip {step}: {v}"
        if phase == "example":
            text = "practice"
        else:
            text = _answer_for(tuples, stim[order[int(pos)]], plan_p)
            done += 1
        page.fill("#answer", text)
        page.click("#submit")
        page.wait_for_selector(f'body:not([data-step="{step}"])', state="attached", timeout=10000)


def test_browser_experiment_recovers_planted_effect(tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    stimdir, tuples = make_fake_stimdir(tmp_path / "stim", sizes=((32, 24), (64, 48)), duration_s=0.3)
    db = tmp_path / "exp.sqlite"
    srv = make_server(stimdir, db, port=0, admin_token=TOKEN)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    pids = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            try:
                for p, plan_p in enumerate(PLAN):
                    ctx = browser.new_context()
                    ctx.add_init_script("(() => { const play = HTMLMediaElement.prototype.play;"
                                        " HTMLMediaElement.prototype.play = function () {"
                                        " this.playbackRate = 2; return play.call(this); }; })()")
                    page = ctx.new_page()
                    errors = []
                    page.on("pageerror", lambda e: errors.append(str(e)))
                    page.goto(srv.url)
                    page.wait_for_selector("#welcome:not([hidden])")
                    page.click("#start")
                    page.wait_for_selector("body[data-step='example-0']", state="attached")
                    pid = page.text_content("#code")
                    pids.append(pid)
                    if p == 1:  # reload mid-way: nothing is lost, it carries on where it was
                        _run_trials(page, db, pid, tuples, plan_p, stop_after=4)
                        page.reload()
                        page.wait_for_selector("body[data-step='trial-4']", state="attached")
                    if p == 2:  # come back in a fresh browser (no local storage) with the code
                        _run_trials(page, db, pid, tuples, plan_p, stop_after=5)
                        ctx.close()
                        ctx = browser.new_context()
                        page = ctx.new_page()
                        page.goto(srv.url)
                        page.fill("#resume-code", pid)
                        page.click("#resume-form button")
                        page.wait_for_selector("body[data-step='trial-5']", state="attached")
                    _run_trials(page, db, pid, tuples, plan_p)
                    page.check("#q1-yes" if p % 2 else "#q1-no")
                    page.check("#q2-no")
                    page.check("#q3-yes" if p == 0 else "#q3-no")
                    page.fill("#q1-comment", "<b>audio and video did not always match</b>" if p % 2 else "")
                    page.click("#finish")
                    page.wait_for_selector("#done:not([hidden])")
                    assert not errors, errors
                    ctx.close()
                # the admin page shows everyone finished and escapes their text
                ctx = browser.new_context()
                page = ctx.new_page()
                resp = page.goto(srv.url + "admin?token=wrong")
                assert resp.status == 403
                page.goto(srv.url + f"admin?token={TOKEN}")
                assert page.locator("tbody tr").count() == len(PLAN)
                assert "5 finished" in page.text_content("main")
                ctx.close()
            finally:
                browser.close()
    finally:
        srv.shutdown()
        srv.server_close()

    conn = sqlite3.connect(db)
    assert conn.execute("SELECT COUNT(*) FROM responses WHERE phase='trial'").fetchone()[0] == len(PLAN) * 12
    assert conn.execute("SELECT COUNT(*) FROM responses WHERE phase='example'").fetchone()[0] == len(PLAN) * 2
    assert conn.execute("SELECT MIN(plays) FROM responses").fetchone()[0] >= 1
    assert conn.execute("SELECT COUNT(*) FROM questions").fetchone()[0] == len(PLAN)
    conn.close()

    out = tmp_path / "analysis"
    res = analyse(db, tuples, out)
    assert res["n_complete"] == len(PLAN) and res["types"] == TYPES and res["sizes"] == SIZES
    # every participant's cell counts are exactly the planted ones
    label = res["participant_labels"]
    counts = np.array(res["cell_counts_mcgurk_any"])
    order = sorted(range(len(pids)), key=lambda i: int(label[pids[i]][1:]))
    assert_allclose(counts, PLAN[order])
    real, synth = np.array(res["cell_means"]["any"]["mcgurk"]["mean"])
    assert_allclose(real, PLAN[:, 0].mean(axis=0))
    assert_allclose(synth, PLAN[:, 1].mean(axis=0))
    assert real.mean() / 3 > 0.7 and synth.mean() / 3 < 0.4
    # the ANOVA finds the planted type effect, and equals the ANOVA of the plan itself
    want = rm_anova_2way(PLAN.astype(float), names=("type", "size"))
    got = res["anova"]["any"]
    for name in ("type", "size", "type x size"):
        assert_allclose(got[name]["F"], want[name].F)
    assert got["type"]["p"] < 0.05
    # the Expected scheme agrees here (all answers are the listed words)
    assert_allclose(np.array(res["cell_counts_mcgurk_any"]).sum(), PLAN.sum())
    assert res["questions"]["q1"]["yes"] == 2 and res["questions"]["q3"]["yes"] == 1
    assert res["per_tuple"]["real"][tuples.tuples[0].id]["mcgurk"] == 1.0  # first tuple: McGurk when k >= 1
    for f in ("fig12_2_participants_any.png", "fig12_4_mean_mcgurk_any.png", "fig12_6_tuples_synthetic.png",
              "fig12_7_tuples_real.png", "report.md", "coded_responses.csv"):
        assert (out / f).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "type: F(1, 4) =" in report
