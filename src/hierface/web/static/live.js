// hierface live page: one WebSocket stream; audio goes out at real-time pace (microphone, a file,
// spoken text, or silence between them), stamped JPEG frames come back and are shown when their
// audio plays. Protocol: docs/live.md.
(function () {
  "use strict";
  const RATE = 16000;            // what the server wants
  const CHUNK = 320;             // 20 ms at 16 kHz per message
  const EXTRA_DELAY_S = 0.20;    // playback buffer beyond the lookahead (network + rendering)
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const $ = (id) => document.getElementById(id);
  const face = $("face"), statusEl = $("status"), statsEl = $("stats");

  let ctx = null, node = null, ws = null, mic = null, micNode = null;
  let mode = "silence";          // silence | mic | file
  let fileSamples = null, filePos = 0;   // 16 kHz Float32Array being streamed
  let resampleFrac = 0, lastIn = 0;      // linear resampler state (context rate -> 16 kHz)
  let out16 = [];                        // 16 kHz samples waiting to be sent
  let sent = 0;                          // 16 kHz samples sent so far (the audio clock)
  let delayLine = null, delayLen = 0, delayPos = 0;  // plays what was sent, delayLen samples late (context rate)
  let lookaheadS = 0.12, fps = 25;
  const frames = [];                     // [time_s, index, blob url] waiting to be shown
  let shown = -1, received = 0, late = 0, lastUrl = null;
  let playedAt = 0, playedPos = 0;       // context time and audio-clock position of the last output block

  function setStatus(t) { statusEl.textContent = t; document.body.dataset.mode = mode; }

  function wsUrl() {
    const u = new URL("/ws", location.href);
    u.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    if (token) u.searchParams.set("token", token);
    return u.toString();
  }

  function headers(extra) {
    const h = Object.assign({}, extra || {});
    if (token) h["X-Token"] = token;
    return h;
  }

  function toInt16(f32) {
    const a = new Int16Array(f32.length);
    for (let i = 0; i < f32.length; i++) {
      const v = Math.max(-1, Math.min(1, f32[i]));
      a[i] = v < 0 ? v * 32768 : v * 32767;
    }
    return a;
  }

  // context-rate samples -> 16 kHz by linear interpolation (state kept across blocks)
  function resampleInto(input) {
    const step = ctx.sampleRate / RATE;
    let pos = resampleFrac;
    while (pos < input.length) {
      const i = Math.floor(pos), f = pos - i;
      const a = i === 0 ? lastIn : input[i - 1], b = input[i];
      out16.push(a + (b - a) * f);
      pos += step;
    }
    resampleFrac = pos - input.length;
    lastIn = input[input.length - 1];
  }

  function onAudio(ev) {
    const n = ev.inputBuffer.length;
    const input = ev.inputBuffer.getChannelData(0);
    const block = new Float32Array(n);
    if (mode === "mic") {
      block.set(input);
    } else if (mode === "file" && fileSamples) {
      for (let i = 0; i < n; i++) {           // fileSamples are at the context rate
        block[i] = filePos < fileSamples.length ? fileSamples[filePos++] : 0;
      }
      if (filePos >= fileSamples.length) { mode = "silence"; fileSamples = null; setStatus("listening"); }
    }
    resampleInto(block);
    while (out16.length >= CHUNK && ws && ws.readyState === WebSocket.OPEN) {
      const chunk = out16.splice(0, CHUNK);
      ws.send(toInt16(chunk).buffer);
      sent += CHUNK;
    }
    // play the same audio delayLen samples later (microphone: silence, no echo)
    const output = ev.outputBuffer.getChannelData(0);
    for (let i = 0; i < n; i++) {
      output[i] = delayLine[delayPos];
      delayLine[delayPos] = mode === "mic" ? 0 : block[i];
      delayPos = (delayPos + 1) % delayLen;
    }
    playedAt = ctx.currentTime;
    playedPos = sent / RATE - delayLen / ctx.sampleRate;
  }

  function showFrames() {
    const now = playedPos + (ctx ? Math.max(0, ctx.currentTime - playedAt) : 0);
    let pick = -1;
    for (let k = 0; k < frames.length && frames[k][0] <= now; k++) pick = k;
    if (pick >= 0) {
      const [t, index, url] = frames[pick];
      if (now - t > 2 / fps) late += 1;
      for (let k = 0; k < pick; k++) URL.revokeObjectURL(frames[k][2]);
      frames.splice(0, pick + 1);
      if (lastUrl) URL.revokeObjectURL(lastUrl);
      face.src = url; lastUrl = url; shown = index;
      document.body.dataset.frame = String(index);
    }
    statsEl.textContent = `frames received ${received}, shown #${shown}, late ${late}, audio sent ${(sent / RATE).toFixed(1)} s`;
    requestAnimationFrame(showFrames);
  }

  function onMessage(ev) {
    if (typeof ev.data === "string") {
      const msg = JSON.parse(ev.data);
      if (msg.type === "ready") {
        lookaheadS = msg.lookahead_ms / 1000; fps = msg.fps;
        setStatus(`live: ${msg.method}, lookahead ${msg.lookahead_ms} ms`);
        document.body.dataset.ready = "1";
      } else if (msg.type === "busy" || msg.type === "error") {
        setStatus(msg.message);
      }
      return;
    }
    const dv = new DataView(ev.data);
    const index = dv.getUint32(4, true), t = dv.getFloat64(8, true);
    const url = URL.createObjectURL(new Blob([ev.data.slice(16)], { type: "image/jpeg" }));
    frames.push([t, index, url]);
    received += 1;
    document.body.dataset.received = String(received);
  }

  async function start() {
    ctx = new AudioContext();
    delayLen = Math.round((lookaheadS + EXTRA_DELAY_S) * ctx.sampleRate);
    delayLine = new Float32Array(delayLen);
    node = ctx.createScriptProcessor(1024, 1, 1);
    node.onaudioprocess = onAudio;
    node.connect(ctx.destination);
    ws = new WebSocket(wsUrl());
    ws.binaryType = "arraybuffer";
    ws.onmessage = onMessage;
    ws.onclose = (ev) => { setStatus(`stream closed (${ev.code}${ev.reason ? ": " + ev.reason : ""})`); };
    const start = { type: "start", sample_rate: RATE, channels: 1, format: "pcm_s16le" };
    if (params.get("method")) start.method = params.get("method");           // e.g. /?method=sam
    if (params.get("lookahead_ms")) start.lookahead_ms = Number(params.get("lookahead_ms"));
    ws.onopen = () => ws.send(JSON.stringify(start));
    requestAnimationFrame(showFrames);
  }

  async function ensureStarted() {
    if (!ctx) await start();
    if (ctx.state === "suspended") await ctx.resume();
  }

  async function playBuffer(arrayBuffer) {
    await ensureStarted();
    const buf = await ctx.decodeAudioData(arrayBuffer);
    const ch = buf.getChannelData(0);
    fileSamples = new Float32Array(ch);  // context rate
    filePos = 0;
    mode = "file";
    setStatus("playing");
  }

  $("talk").addEventListener("click", async () => {
    await ensureStarted();
    if (mode === "mic") { mode = "silence"; document.body.dataset.state = "idle"; setStatus("listening"); return; }
    try {
      if (!mic) {
        mic = await navigator.mediaDevices.getUserMedia({ audio: { echoCancellation: true, noiseSuppression: false } });
        micNode = ctx.createMediaStreamSource(mic);
        micNode.connect(node);
      }
      mode = "mic"; document.body.dataset.state = "talking"; setStatus("talking: the head follows your voice");
    } catch (e) { setStatus("no microphone: " + e.message); }
  });

  $("file").addEventListener("change", async (ev) => {
    const f = ev.target.files[0];
    if (f) await playBuffer(await f.arrayBuffer());
  });

  $("say-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const text = $("say-text").value.trim();
    if (!text) return;
    const r = await fetch("/say", { method: "POST", headers: headers({ "Content-Type": "application/json" }),
                                    body: JSON.stringify({ text }) });
    if (!r.ok) { setStatus((await r.json()).error); return; }
    await playBuffer(await r.arrayBuffer());
  });

  $("stop").addEventListener("click", () => {
    mode = "silence"; fileSamples = null; document.body.dataset.state = "idle"; setStatus("listening");
  });

  fetch("/info", { headers: headers() }).then((r) => r.json()).then((info) => {
    if (info.error) { setStatus(info.error); return; }
    lookaheadS = info.lookahead_ms / 1000;
    const box = $("behaviours");
    for (const name of info.behaviours) {
      const b = document.createElement("button");
      b.type = "button"; b.textContent = name.replace("_", " "); b.dataset.behaviour = name;
      b.addEventListener("click", async () => {
        await ensureStarted();
        if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "behaviour", name }));
      });
      box.appendChild(b);
    }
    setStatus("press Talk, play a file or type something to say (the head starts with the first of them)");
    document.body.dataset.info = "1";
  });
})();
