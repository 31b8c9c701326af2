// cuas view: the page. Plain JS + canvas; events from the server over Server-Sent Events
// (/events: the snapshot first, then live). Every coordinate is site ENU metres.
"use strict";
const S = { site: null, arrays: new Map(), tracks: new Map(), bearings: new Map(),
            truth: [], panels: new Map() };
const TRAIL = 120, HIST = 120, STALE_S = 10;
const $ = (id) => document.getElementById(id);
const fmt = (v, d = 1) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(d);

function onSite(ev) {
  S.site = ev;
  $("title").textContent = "cuas view: " + ev.site;
  $("mode").textContent = ev.mode;
  for (const a of ev.arrays) { S.arrays.set(a.id, a); panel(a.id); }
}

function onTrack(ev) {
  let t = S.tracks.get(ev.key);
  if (!t) { t = { trail: [], first: performance.now() }; S.tracks.set(ev.key, t); }
  t.ev = ev; t.seen = performance.now(); t.seenWall = Date.now();
  if (ev.status === "deleted") { S.tracks.delete(ev.key); return; }
  if (ev.pos) { t.trail.push(ev.pos); if (t.trail.length > TRAIL) t.trail.shift(); }
}

function panel(id) {
  let p = S.panels.get(id);
  if (p) return p;
  const div = document.createElement("div");
  div.className = "panel"; div.id = "array-" + id; div.dataset.seq = "-1";
  div.innerHTML = `<h2>array ${id}</h2><div class="kv"></div>
    <canvas class="spec" width="300" height="96" title="spectrogram (log bands, last minutes)"></canvas>
    <canvas class="wa" width="300" height="60" title="W (s, green) and alpha (blue)"></canvas>`;
  $("arrays").appendChild(div);
  p = { div, kv: div.querySelector(".kv"), spec: div.querySelector(".spec"),
        wa: div.querySelector(".wa"), W: [], alpha: [] };
  S.panels.set(id, p);
  return p;
}

function onStatus(ev) {
  const p = panel(ev.array), c = ev.counters || {}, st = ev.step || {}, lat = ev.latency_ms || {};
  p.div.dataset.seq = String(ev.seq);
  p.div.dataset.chunks = String(c.chunks_in);
  p.div.dataset.updated = String(Date.now());
  const rows = [["level dBFS", fmt(ev.level_dbfs)], ["track", st.status || "–"],
    ["Q", fmt(st.Q, 3)], ["D", fmt(st.D, 3)], ["C_clo", fmt(st.C_clo, 3)], ["xi_bar", fmt(st.xi_bar, 3)],
    ["W s", fmt(st.W, 2)], ["alpha", fmt(st.alpha, 2)],
    ["chunks in", c.chunks_in], ["lost", c.chunks_lost], ["steps", c.steps], ["queued", c.queued],
    ["lat p50 ms", fmt(lat.p50, 2)], ["p99 ms", fmt(lat.p99, 2)], ["resets", c.stream_resets], ["seq", ev.seq]];
  p.kv.innerHTML = rows.map(([k, v]) => `<span>${k}</span><span class="v-${k.split(" ")[0]}">${v ?? "–"}</span>`).join("");
  if (ev.spec && ev.spec.cols > 0) drawSpec(p.spec, ev.spec);
  p.W.push(st.W ?? NaN); p.alpha.push(st.alpha ?? NaN);
  if (p.W.length > HIST) { p.W.shift(); p.alpha.shift(); }
  drawWA(p);
}

function drawSpec(cv, spec) {
  const g = cv.getContext("2d"), bytes = atob(spec.data), n = spec.cols, b = spec.bands;
  const w = cv.width, h = cv.height;
  g.drawImage(cv, -n, 0);  // scroll left by one pixel per column
  const img = g.createImageData(n, h);
  for (let x = 0; x < n; x++) for (let y = 0; y < h; y++) {
    const band = Math.min(b - 1, Math.floor((h - 1 - y) * b / h));
    const v = bytes.charCodeAt(x * b + band), i = 4 * (y * n + x);
    const s = Math.max(0, Math.min(1, (v - 80) / 150));  // about -82 .. -12 dB per band
    img.data[i] = 255 * Math.min(1, 2 * s); img.data[i + 1] = 255 * Math.max(0, 2 * s - 1);
    img.data[i + 2] = 90 * (1 - s); img.data[i + 3] = 255;
  }
  g.putImageData(img, w - n, 0);
}

function drawWA(p) {
  const g = p.wa.getContext("2d"), w = p.wa.width, h = p.wa.height;
  g.fillStyle = "#000"; g.fillRect(0, 0, w, h);
  const line = (vals, max, color) => {
    g.strokeStyle = color; g.beginPath();
    vals.forEach((v, i) => { if (!isFinite(v)) return; const x = w - (vals.length - 1 - i) * w / HIST;
      const y = h - 2 - (h - 4) * Math.min(v / max, 1); i ? g.lineTo(x, y) : g.moveTo(x, y); });
    g.stroke();
  };
  line(p.W, 2.0, "#6c6"); line(p.alpha, 1.0, "#69f");
  g.fillStyle = "#888"; g.fillText("W 0..2 s", 3, 10); g.fillText("alpha 0..1", 60, 10);
}

function extent() {
  const pts = [];
  for (const a of S.arrays.values()) pts.push(a.origin);
  for (const t of S.tracks.values()) for (const q of t.trail) pts.push(q);
  for (const q of S.truth) pts.push(q);
  let x0 = -25, x1 = 25, y0 = -25, y1 = 25;
  for (const q of pts) { x0 = Math.min(x0, q[0]); x1 = Math.max(x1, q[0]); y0 = Math.min(y0, q[1]); y1 = Math.max(y1, q[1]); }
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2, half = 0.6 * Math.max(x1 - x0, y1 - y0);
  return { cx, cy, half };
}

function drawPlan() {
  const cv = $("plan"), g = cv.getContext("2d"), W = cv.width, H = cv.height;
  const e = extent(), k = W / (2 * e.half);
  const X = (p) => W / 2 + (p[0] - e.cx) * k, Y = (p) => H / 2 - (p[1] - e.cy) * k;
  g.fillStyle = "#0b0d10"; g.fillRect(0, 0, W, H);
  const step = [5, 10, 25, 50, 100, 250, 500, 1000].find((s) => s * k > 60) || 2000;
  g.strokeStyle = "#1e2530"; g.fillStyle = "#557"; g.lineWidth = 1;
  for (let v = Math.floor((e.cx - e.half) / step) * step; v <= e.cx + e.half; v += step) {
    g.beginPath(); g.moveTo(X([v, 0]), 0); g.lineTo(X([v, 0]), H); g.stroke(); g.fillText(v + " m", X([v, 0]) + 2, H - 4); }
  for (let v = Math.floor((e.cy - e.half) / step) * step; v <= e.cy + e.half; v += step) {
    g.beginPath(); g.moveTo(0, Y([0, v])); g.lineTo(W, Y([0, v])); g.stroke(); g.fillText(v + " m", 2, Y([0, v]) - 2); }
  g.fillStyle = "#aaa"; g.fillText("N ↑  (site ENU, m)", W - 120, 14);
  if (S.truth.length) {
    g.strokeStyle = "#fff"; g.setLineDash([4, 4]); g.beginPath();
    S.truth.forEach((q, i) => i ? g.lineTo(X(q), Y(q)) : g.moveTo(X(q), Y(q))); g.stroke(); g.setLineDash([]);
    const q = S.truth[S.truth.length - 1]; g.strokeStyle = "#fff";
    g.beginPath(); g.moveTo(X(q) - 6, Y(q) - 6); g.lineTo(X(q) + 6, Y(q) + 6); g.moveTo(X(q) + 6, Y(q) - 6); g.lineTo(X(q) - 6, Y(q) + 6); g.stroke();
  }
  for (const b of S.bearings.values()) {
    const o = b.origin, u = b.u, hn = Math.hypot(u[0], u[1]);
    if (hn < 1e-6) continue;
    const L = (b.range_m ? Math.min(b.range_m * hn, 3 * e.half) : 3 * e.half) / hn;
    g.strokeStyle = "rgba(90,170,255,0.7)"; g.beginPath(); g.moveTo(X(o), Y(o));
    g.lineTo(X([o[0] + u[0] * L, o[1] + u[1] * L]), Y([o[0] + u[0] * L, o[1] + u[1] * L])); g.stroke();
  }
  for (const a of S.arrays.values()) {
    const x = X(a.origin), y = Y(a.origin);
    g.fillStyle = "#fc3"; g.beginPath(); g.moveTo(x, y - 8); g.lineTo(x - 7, y + 6); g.lineTo(x + 7, y + 6); g.fill();
    g.fillText(a.id, x + 9, y + 4);
  }
  for (const t of S.tracks.values()) {
    const ev = t.ev; if (!ev.pos) continue;
    const col = ev.status === "confirmed" ? "#7e7" : ev.status === "tentative" ? "#ec6" : "#999";
    g.strokeStyle = col; g.globalAlpha = 0.6; g.beginPath();
    t.trail.forEach((q, i) => i ? g.lineTo(X(q), Y(q)) : g.moveTo(X(q), Y(q))); g.stroke(); g.globalAlpha = 1;
    if (ev.cov_en) {  // 2-sigma ellipse of the horizontal covariance
      const [[a, b], [, c]] = ev.cov_en, tr = (a + c) / 2, dd = Math.sqrt(((a - c) / 2) ** 2 + b * b);
      const l1 = Math.max(tr + dd, 0), l2 = Math.max(tr - dd, 0), ang = Math.atan2(l1 - a, b || 1e-12);
      g.beginPath(); g.ellipse(X(ev.pos), Y(ev.pos), Math.max(2 * Math.sqrt(l1) * k, 1), Math.max(2 * Math.sqrt(l2) * k, 1),
        b === 0 ? (a >= c ? 0 : Math.PI / 2) : -ang, 0, 2 * Math.PI); g.stroke();
    }
    g.fillStyle = col; g.beginPath(); g.arc(X(ev.pos), Y(ev.pos), 4, 0, 2 * Math.PI); g.fill();
    g.fillText(ev.key, X(ev.pos) + 6, Y(ev.pos) - 6);
  }
}

function drawTable() {
  const now = performance.now(), body = $("tracks").tBodies[0], keep = new Set();
  for (const [key, t] of S.tracks) {
    const age = (now - t.seen) / 1000;
    if (age > STALE_S) { S.tracks.delete(key); continue; }
    keep.add(key);
    const ev = t.ev, id = "track-" + key;
    let tr = document.getElementById(id);
    if (!tr) { tr = body.insertRow(); tr.id = id; }
    tr.dataset.status = ev.status; tr.dataset.seen = String(t.seenWall);
    const p = ev.pos || [NaN, NaN, NaN];
    tr.innerHTML = `<td>${key}</td><td>${ev.status}</td><td>${fmt(p[0])}</td><td>${fmt(p[1])}</td><td>${fmt(p[2])}</td>` +
      `<td>${fmt(ev.speed)}</td><td>${fmt(age)}</td><td>${ev.icao || "–"}</td>`;
  }
  for (const tr of [...body.rows]) if (!keep.has(tr.id.slice(6))) tr.remove();
}

function handle(ev) {
  switch (ev.kind) {
    case "site": onSite(ev); break;
    case "track": onTrack(ev); break;
    case "bearing": S.bearings.set(ev.array, ev); break;
    case "status": onStatus(ev); break;
    case "truth": S.truth.push(ev.pos); if (S.truth.length > 4 * TRAIL) S.truth.shift(); break;
    case "replay": $("replay").textContent = `replay ${fmt(ev.t_s)} / ${fmt(ev.duration_s)} s${ev.done ? " (done)" : ""}`;
      document.body.dataset.replayDone = String(!!ev.done); break;
  }
}

function connect() {
  const es = new EventSource("events");
  es.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "ok"; };
  es.onerror = () => { $("conn").textContent = "reconnecting"; $("conn").className = "lost"; };
  es.onmessage = (m) => { try { handle(JSON.parse(m.data)); } catch (e) { console.error(e); } };
}

connect();
setInterval(() => { drawPlan(); drawTable(); }, 250);
