// McGurk experiment client. Every answer goes straight to the server; the page only keeps the
// participant code (in the address and local storage) so a reload resumes where it was.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const sections = ["welcome", "trial", "questions", "done"];
  let state = null;
  let plays = 0;
  let shownAt = 0;
  let busy = false;

  function show(name) {
    for (const s of sections) $(s).hidden = s !== name;
  }
  function message(text) { $("message").textContent = text || ""; }

  async function api(method, path, body) {
    const opts = { method, headers: {} };
    if (body !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    const r = await fetch(path, opts);
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    if (!r.ok) {
      const err = new Error((data && data.error) || ("HTTP " + r.status));
      err.status = r.status;
      throw err;
    }
    return data;
  }

  function remember(pid) {
    try { localStorage.setItem("mcgurk_pid", pid); } catch (e) { /* private mode */ }
    const u = new URL(window.location.href);
    if (u.searchParams.get("pid") !== pid) {
      u.searchParams.set("pid", pid);
      history.replaceState(null, "", u.toString());
    }
    $("code").textContent = pid;
    $("code-note").hidden = false;
  }

  function render(s) {
    state = s;
    remember(s.participant_id);
    // where the participant is, for styling and automated checks: "trial-3", "questions", "done"
    document.body.dataset.step = s.position === null || s.position === undefined ? s.phase : s.phase + "-" + s.position;
    if (s.phase === "example" || s.phase === "trial") return showTrial(s);
    if (s.phase === "questions") return showQuestions(s);
    show("done");
  }

  function showTrial(s) {
    show("trial");
    $("progress").textContent = s.phase === "example"
      ? "Practice clip " + (s.position + 1) + " of " + s.n_examples
      : "Clip " + (s.position + 1) + " of " + s.n_trials;
    const v = $("video");
    v.pause();
    v.width = s.video.width;
    v.height = s.video.height;
    v.src = s.video.url;
    v.load();
    plays = 0;
    shownAt = performance.now();
    $("play").textContent = "Play";
    $("play").disabled = false;
    $("answer").value = "";
    $("answer").disabled = true;
    $("submit").disabled = true;
    message("");
  }

  function ready() {
    $("answer").disabled = false;
    $("submit").disabled = false;
    $("play").textContent = "Replay";
    $("play").disabled = false;
    $("answer").focus();
  }

  function play() {
    const v = $("video");
    $("play").disabled = true;
    plays += 1;
    v.currentTime = 0;
    const p = v.play();
    if (p && p.catch) p.catch(() => { message("The clip could not be played; press Play again."); $("play").disabled = false; });
  }

  async function submit(ev) {
    ev.preventDefault();
    if (busy || !state) return;
    const text = $("answer").value.trim();
    if (!text) { message("Please type the word you heard (your best guess)."); return; }
    busy = true;
    try {
      const s = await api("POST", "/api/participants/" + encodeURIComponent(state.participant_id) + "/responses", {
        phase: state.phase, position: state.position, response: text, plays: plays,
        elapsed_ms: Math.round(performance.now() - shownAt),
      });
      render(s);
    } catch (e) {
      if (e.status === 409) { await load(state.participant_id); message("Already saved - continuing."); }
      else message(e.message);
    } finally { busy = false; }
  }

  function showQuestions(s) {
    show("questions");
    const list = $("question-list");
    list.textContent = "";
    s.questions.forEach((q, i) => {
      const d = document.createElement("fieldset");
      d.className = "question";
      const lg = document.createElement("legend");
      lg.textContent = (i + 1) + ") " + q.text;
      d.appendChild(lg);
      for (const val of ["yes", "no"]) {
        const lab = document.createElement("label");
        const r = document.createElement("input");
        r.type = "radio"; r.name = q.key; r.value = val; r.id = q.key + "-" + val;
        lab.appendChild(r);
        lab.appendChild(document.createTextNode(" " + val + "  "));
        d.appendChild(lab);
      }
      const t = document.createElement("textarea");
      t.id = q.key + "-comment"; t.maxLength = 1000; t.placeholder = "Comments (optional)";
      d.appendChild(t);
      list.appendChild(d);
    });
  }

  async function finish(ev) {
    ev.preventDefault();
    if (busy) return;
    const body = {};
    for (const q of state.questions) {
      const c = document.querySelector("input[name='" + q.key + "']:checked");
      if (!c) { message("Please answer every question (yes or no)."); return; }
      body[q.key] = c.value;
      body[q.key + "_comment"] = $(q.key + "-comment").value;
    }
    busy = true;
    try { render(await api("POST", "/api/participants/" + encodeURIComponent(state.participant_id) + "/questions", body)); }
    catch (e) { message(e.message); }
    finally { busy = false; }
  }

  async function load(pid) {
    try { render(await api("GET", "/api/participants/" + encodeURIComponent(pid))); return true; }
    catch (e) {
      if (e.status === 404) {
        try { localStorage.removeItem("mcgurk_pid"); } catch (x) { /* ignore */ }
        show("welcome");
        message("That participant code is not known here.");
      } else message(e.message);
      return false;
    }
  }

  async function start() {
    if (busy) return;
    busy = true;
    try { render(await api("POST", "/api/participants", {})); }
    catch (e) { message(e.message); }
    finally { busy = false; }
  }

  document.addEventListener("DOMContentLoaded", () => {
    const v = $("video");
    v.addEventListener("ended", ready);
    v.addEventListener("error", () => { message("This clip cannot be played in this browser."); ready(); });
    $("play").addEventListener("click", play);
    $("answer-form").addEventListener("submit", submit);
    $("questions-form").addEventListener("submit", finish);
    $("start").addEventListener("click", start);
    $("resume-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      const c = $("resume-code").value.trim();
      if (c) load(c);
    });
    const pid = new URL(window.location.href).searchParams.get("pid") ||
      (function () { try { return localStorage.getItem("mcgurk_pid"); } catch (e) { return null; } })();
    if (pid) load(pid); else show("welcome");
  });
})();
