// koma's previs viewer: the capture and its limited animation as stick figures in an
// orbitable 3D view (plain 2D canvas, own perspective projection), and a strip of the last
// seconds under them: part speeds, keys, walls and the timing chart of drawings.
// Live it reads koma's WebSocket (/ws); offline (`koma bake --html`) the same messages are
// embedded in the page (#koma-data) and a slider scrubs through them. Read-only.
(function () {
  'use strict';
  const $ = (id) => document.getElementById(id);
  const STRIP_S = 5;      // seconds the strip shows
  const KEEP_S = 8;       // seconds of strip data kept live
  const RAW = '#7fb0ff', LIM = '#ff9a3c';
  const PART_COLOURS = ['#e8e8e8', '#66d9a8', '#f2c14e', '#c78bff', '#ff6f91', '#5ec8f2'];
  const KIND = { k: 'key', f: 'key', l: 'key', i: 'inbetween' };

  const streams = new Map();
  let current = null;
  let chosen = false; // the operator picked a stream
  let offline = false;
  let playing = true;
  let playFrom = null; // offline playback: [performance.now(), frame]

  // --- the messages ---------------------------------------------------------------------
  function newStream(m) {
    return {
      info: m, ft: 1 / m.fps, raw: null, lim: null, f: 0, poses: [],
      speedF: [], speedV: [], keys: [], walls: [], drawings: [], stats: null, ended: null,
      drawn: 0, floor: null, maxSpeed: 1, firstF: null, lastF: 0,
    };
  }

  function onMessage(m) {
    if (m.type === 'stream') {
      streams.set(m.id, newStream(m));
      offline = offline || m.offline;
      const c = streams.get(current);
      // Until someone chooses, the page shows the first stream that started (the lowest
      // number) that is still playing.
      if (current === null || !c || c.ended || (!chosen && m.id < current)) current = m.id;
      refreshSelector();
    } else if (m.type === 'end') {
      const s = streams.get(m.id);
      if (s) { s.ended = m.reason; refreshSelector(); }
    } else if (m.type === 'tick') {
      const s = streams.get(m.id);
      if (!s) return;
      if (m.raw || m.lim) {
        const f = (m.lim || m.raw).f;
        if (m.raw) s.raw = m.raw.p;
        if (m.lim) s.lim = m.lim.p;
        s.f = f;
        if (s.firstF === null) s.firstF = f;
        s.lastF = Math.max(s.lastF, f);
        if (s.floor === null) s.floor = minY(m.raw ? m.raw.p : m.lim.p);
        if (offline) s.poses.push({ f: f, raw: s.raw, lim: s.lim });
      }
      for (const r of m.speeds || []) {
        for (let i = 0; i * r.n < r.v.length; i++) {
          s.speedF.push(r.f + i);
          s.speedV.push(r.v.slice(i * r.n, i * r.n + r.n));
        }
      }
      for (const k of m.keys || []) s.keys.push(k);
      for (const w of m.walls || []) s.walls.push(w);
      for (const d of m.drawings || []) s.drawings.push(d);
      if (m.stats) s.stats = m.stats;
      if (!offline) trim(s);
    }
  }

  function trim(s) {
    const old = s.f - KEEP_S / s.ft;
    let n = 0;
    while (n < s.speedF.length && s.speedF[n] < old) n++;
    if (n > 256) { s.speedF.splice(0, n); s.speedV.splice(0, n); }
    const cut = (a, at) => { let i = 0; while (i < a.length && at(a[i]) < old) i++; if (i > 64) a.splice(0, i); };
    cut(s.keys, (k) => k[1]);
    cut(s.walls, (w) => w[1]);
    cut(s.drawings, (d) => d[3]);
  }

  function minY(p) {
    let y = Infinity;
    for (let i = 1; i < p.length; i += 3) y = Math.min(y, p[i]);
    return y;
  }

  function refreshSelector() {
    const sel = $('koma-stream');
    sel.innerHTML = '';
    for (const [id, s] of [...streams].sort((a, b) => a[0] - b[0])) {
      const o = document.createElement('option');
      o.value = id;
      o.textContent = s.info.name + (s.ended ? ' (ended)' : '');
      if (id === current) o.selected = true;
      sel.appendChild(o);
    }
    const s = streams.get(current);
    if (offline && s) setupScrub(s);
  }
  $('koma-stream').addEventListener('change', (e) => {
    current = Number(e.target.value);
    chosen = true;
    const s = streams.get(current);
    if (offline && s) setupScrub(s);
  });

  // --- offline: scrubbing ---------------------------------------------------------------
  function setupScrub(s) {
    $('koma-scrub').hidden = false;
    const t = $('koma-time');
    t.min = s.firstF || 0;
    t.max = s.lastF;
    t.value = t.min;
    playFrom = [performance.now(), Number(t.min)];
    showFrame(s, Number(t.min));
  }
  function showFrame(s, f) {
    // The last pose at or before f (binary search).
    let lo = 0, hi = s.poses.length - 1;
    if (hi < 0) return;
    while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (s.poses[mid].f <= f) lo = mid; else hi = mid - 1; }
    const p = s.poses[lo];
    s.raw = p.raw; s.lim = p.lim; s.f = f;
    $('koma-time').value = f;
    $('koma-clock').textContent = (f * s.ft).toFixed(2) + ' s / ' + (s.lastF * s.ft).toFixed(2) + ' s';
  }
  $('koma-time').addEventListener('input', (e) => {
    const s = streams.get(current);
    if (!s) return;
    playing = false; $('koma-play').textContent = 'play';
    showFrame(s, Number(e.target.value));
  });
  $('koma-play').addEventListener('click', () => {
    const s = streams.get(current);
    if (!s) return;
    playing = !playing;
    $('koma-play').textContent = playing ? 'pause' : 'play';
    let f = Number($('koma-time').value);
    if (playing && f >= s.lastF) f = s.firstF || 0;
    playFrom = [performance.now(), f];
  });

  // --- the 3D view ----------------------------------------------------------------------
  const cam = { yaw: 0.5, pitch: 0.18, dist: 2.6, cx: null, cy: null, cz: null };
  function resetCam() { cam.yaw = 0.5; cam.pitch = 0.18; cam.dist = 2.6; }
  const view = $('koma-view');
  let drag = null;
  view.addEventListener('pointerdown', (e) => { drag = [e.clientX, e.clientY]; view.setPointerCapture(e.pointerId); });
  view.addEventListener('pointerup', () => { drag = null; });
  view.addEventListener('pointermove', (e) => {
    if (!drag) return;
    cam.yaw += (e.clientX - drag[0]) * 0.01;
    cam.pitch = Math.max(-1.4, Math.min(1.4, cam.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
  });
  view.addEventListener('wheel', (e) => {
    e.preventDefault();
    cam.dist = Math.max(0.8, Math.min(20, cam.dist * Math.exp(e.deltaY * 0.001)));
  }, { passive: false });
  view.addEventListener('dblclick', resetCam);

  function fit(c) {
    const r = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * r)), h = Math.max(1, Math.round(c.clientHeight * r));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    return r;
  }

  // Positions are in 1/1000 of the body's extent (see `q`): work in extents.
  function project(x, y, z, W, H) {
    const dx = x - cam.cx, dy = y - cam.cy, dz = z - cam.cz;
    const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
    const x1 = cy * dx + sy * dz, z1 = -sy * dx + cy * dz;
    const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
    const y2 = cp * dy - sp * z1, z2 = sp * dy + cp * z1;
    const depth = cam.dist - z2;
    if (depth < 0.05) return null;
    const f = Math.min(W, H) * 0.9;
    return [W / 2 + f * x1 / depth, H * 0.55 - f * y2 / depth];
  }

  function drawFigure(ctx, s, p, colour, shift, W, H, r) {
    const par = s.info.parents;
    const sc = 1 / 1000;
    const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
    // Side by side: shifted along the camera's right, so they stay apart at any angle.
    const ox = shift * cy, oz = shift * sy;
    const pt = (i) => project(p[3 * i] * sc + ox, p[3 * i + 1] * sc, p[3 * i + 2] * sc + oz, W, H);
    ctx.strokeStyle = colour;
    ctx.lineWidth = 3 * r;
    ctx.lineCap = 'round';
    ctx.beginPath();
    for (let i = 0; i < par.length; i++) {
      if (par[i] < 0) continue;
      const a = pt(par[i]), b = pt(i);
      if (!a || !b) continue;
      ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    }
    ctx.stroke();
    ctx.fillStyle = colour;
    for (let i = 0; i < par.length; i++) {
      const a = pt(i);
      if (a) { ctx.beginPath(); ctx.arc(a[0], a[1], 2.5 * r, 0, 6.2832); ctx.fill(); }
    }
  }

  function drawView(s) {
    const r = fit(view);
    const ctx = view.getContext('2d');
    const W = view.width, H = view.height;
    ctx.fillStyle = '#15171c';
    ctx.fillRect(0, 0, W, H);
    if (!s || (!s.raw && !s.lim)) {
      ctx.fillStyle = '#8a90a0';
      ctx.font = (16 * r) + 'px system-ui, sans-serif';
      ctx.fillText(s ? 'stream ' + s.info.name + ': waiting for frames' : 'waiting for a stream…', 20 * r, 40 * r);
      return;
    }
    const p = s.lim || s.raw;
    // Follow the root gently (a walk leaves the frame otherwise).
    const tx = p[0] / 1000, tz = p[2] / 1000, floor = (s.floor || 0) / 1000;
    const ty = floor + 0.5;
    if (cam.cx === null) { cam.cx = tx; cam.cy = ty; cam.cz = tz; }
    cam.cx += (tx - cam.cx) * 0.08; cam.cz += (tz - cam.cz) * 0.08; cam.cy += (ty - cam.cy) * 0.08;
    // The floor: a grid around the target.
    ctx.strokeStyle = '#2a2e38';
    ctx.lineWidth = 1 * r;
    ctx.beginPath();
    const gx = Math.round(cam.cx * 4) / 4, gz = Math.round(cam.cz * 4) / 4;
    for (let k = -8; k <= 8; k++) {
      const a = project(gx + k / 4, floor, gz - 2, W, H), b = project(gx + k / 4, floor, gz + 2, W, H);
      const c = project(gx - 2, floor, gz + k / 4, W, H), d = project(gx + 2, floor, gz + k / 4, W, H);
      if (a && b) { ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); }
      if (c && d) { ctx.moveTo(c[0], c[1]); ctx.lineTo(d[0], d[1]); }
    }
    ctx.stroke();
    const overlay = $('koma-overlay').checked;
    const gap = overlay ? 0 : 0.45;
    if (s.raw) drawFigure(ctx, s, s.raw, RAW, -gap, W, H, r);
    if (s.lim) drawFigure(ctx, s, s.lim, LIM, gap, W, H, r);
    ctx.fillStyle = '#8a90a0';
    ctx.font = (12 * r) + 'px system-ui, sans-serif';
    ctx.fillText('source frame ' + s.f + ' · ' + (s.f * s.ft).toFixed(2) + ' s', 10 * r, H - 10 * r);
  }

  // --- the strip ------------------------------------------------------------------------
  const strip = $('koma-strip');
  function drawStrip(s) {
    const r = fit(strip);
    const ctx = strip.getContext('2d');
    const W = strip.width, H = strip.height;
    ctx.fillStyle = '#181a20';
    ctx.fillRect(0, 0, W, H);
    if (!s) return;
    const now = s.f * s.ft;
    // Live, the newest data is just past now (the capture runs D ahead); offline, now is
    // the middle.
    const t0 = now - STRIP_S * (offline ? 0.5 : 0.85), t1 = t0 + STRIP_S;
    const L = 70 * r, R = W - 10 * r;
    const X = (t) => L + (t - t0) / (t1 - t0) * (R - L);
    const parts = s.info.parts.length ? s.info.parts : ['body'];
    const rowH = Math.max(8 * r, Math.min(16 * r, (H * 0.35) / parts.length));
    const chartTop = H - rowH * parts.length - 16 * r;
    const sTop = 8 * r, sBot = chartTop - 18 * r;
    ctx.font = (11 * r) + 'px system-ui, sans-serif';
    // Seconds.
    ctx.strokeStyle = '#262a33'; ctx.fillStyle = '#6b7180'; ctx.lineWidth = 1;
    ctx.beginPath();
    for (let t = Math.ceil(t0); t <= t1; t++) { ctx.moveTo(X(t), sTop); ctx.lineTo(X(t), H - 14 * r); ctx.fillText(t + ' s', X(t) + 2 * r, H - 3 * r); }
    ctx.stroke();
    // Speeds: the window's range, the scale easing toward its maximum.
    const ft = s.ft;
    let lo = 0;
    while (lo < s.speedF.length && s.speedF[lo] * ft < t0) lo++;
    let mx = 0.5;
    for (let i = lo; i < s.speedF.length; i++) for (const v of s.speedV[i]) mx = Math.max(mx, v / 1000);
    s.maxSpeed += (mx * 1.1 - s.maxSpeed) * 0.1;
    const Y = (v) => sBot - Math.min(1, v / s.maxSpeed) * (sBot - sTop);
    // The part's keys (its key drawings' source frames) across the curves; every joint's
    // keys and walls as short ticks in two rows above the chart.
    const tickRow = (list, at, y0, h, colour) => {
      ctx.strokeStyle = colour; ctx.lineWidth = 1 * r;
      ctx.beginPath();
      for (const e of list) { const t = at(e) * ft; if (t < t0 || t > t1) continue; ctx.moveTo(X(t), y0); ctx.lineTo(X(t), y0 + h); }
      ctx.stroke();
    };
    const partKeys = s.drawings.filter((d) => KIND[d[2]] === 'key');
    ctx.setLineDash([4 * r, 3 * r]);
    tickRow(partKeys, (d) => d[3], sTop, sBot - sTop, '#ff4d6d');
    ctx.setLineDash([]);
    tickRow(s.keys, (k) => k[1], sBot + 2 * r, 6 * r, '#ff4d6d');
    tickRow(s.walls, (w) => w[1], sBot + 10 * r, 6 * r, '#4a90e2');
    for (let p = 0; p < parts.length; p++) {
      ctx.strokeStyle = PART_COLOURS[p % PART_COLOURS.length];
      ctx.lineWidth = 1.5 * r;
      ctx.beginPath();
      let first = true;
      for (let i = lo; i < s.speedF.length; i++) {
        const t = s.speedF[i] * ft;
        if (t > t1) break;
        const x = X(t), y = Y(s.speedV[i][p] / 1000);
        if (first) { ctx.moveTo(x, y); first = false; } else ctx.lineTo(x, y);
      }
      ctx.stroke();
    }
    ctx.fillStyle = '#8a90a0';
    ctx.fillText('part speed', 6 * r, sTop + 10 * r);
    ctx.fillText(s.maxSpeed.toFixed(1) + ' rad/s', 6 * r, sTop + 24 * r);
    ctx.fillStyle = '#ff4d6d'; ctx.fillText('- - key pose', 6 * r, sTop + 40 * r);
    ctx.font = (9 * r) + 'px system-ui, sans-serif';
    ctx.fillText('joint keys', 6 * r, sBot + 8 * r);
    ctx.fillStyle = '#4a90e2'; ctx.fillText('joint walls', 6 * r, sBot + 16 * r);
    ctx.font = (11 * r) + 'px system-ui, sans-serif';
    // The chart's legend, on the seconds row at the right.
    const ly = H - 3 * r, lb = H - 12 * r;
    ctx.fillStyle = '#181a20'; ctx.fillRect(R - 240 * r, lb - 2 * r, 240 * r, 14 * r);
    ctx.fillStyle = '#8a90a0'; ctx.fillText('drawings:', R - 236 * r, ly);
    ctx.fillStyle = '#ff4d6d'; ctx.fillRect(R - 180 * r, lb, 10 * r, 10 * r);
    ctx.fillStyle = '#8a90a0'; ctx.fillText('key', R - 167 * r, ly);
    ctx.fillStyle = '#ff9a3c'; ctx.fillRect(R - 140 * r, lb + 2 * r, 10 * r, 6 * r);
    ctx.fillStyle = '#8a90a0'; ctx.fillText('inbetween', R - 127 * r, ly);
    ctx.fillStyle = '#4b5060'; ctx.fillRect(R - 66 * r, lb + 4 * r, 14 * r, 2 * r);
    ctx.fillStyle = '#8a90a0'; ctx.fillText('hold', R - 48 * r, ly);
    // The timing chart: per part, each drawing from its grid frame to the next one —
    // a key (tall, dark) or an inbetween (short), and the hold after it as a line.
    const g = s.info.grid_fps || 24;
    for (let p = 0; p < parts.length; p++) {
      const top = chartTop + p * rowH, mid = top + rowH / 2;
      ctx.fillStyle = PART_COLOURS[p % PART_COLOURS.length];
      ctx.fillText(parts[p], 6 * r, mid + 4 * r);
      const ds = s.drawings.filter((d) => d[0] === p);
      for (let i = 0; i < ds.length; i++) {
        const ta = ds[i][1] / g;
        const tb = i + 1 < ds.length ? ds[i + 1][1] / g : Math.max(ta + 1 / g, now);
        if (tb < t0 || ta > t1) continue;
        const key = KIND[ds[i][2]] === 'key';
        const w = Math.max(2 * r, X(ta + 1 / g) - X(ta) - 1);
        ctx.fillStyle = key ? '#ff4d6d' : '#ff9a3c';
        const h = key ? rowH - 2 * r : rowH * 0.55;
        ctx.fillRect(X(ta), mid - h / 2, w, h);
        ctx.strokeStyle = '#4b5060'; ctx.lineWidth = 2 * r;
        ctx.beginPath(); ctx.moveTo(X(ta) + w, mid); ctx.lineTo(X(Math.min(tb, t1)), mid); ctx.stroke();
      }
    }
    // Now: the frame shown above.
    ctx.strokeStyle = '#ffffff'; ctx.lineWidth = 1 * r;
    ctx.beginPath(); ctx.moveTo(X(now), 2 * r); ctx.lineTo(X(now), H - 14 * r); ctx.stroke();
  }

  // --- figures, status, the frame loop --------------------------------------------------
  let frames = 0, fpsAt = performance.now(), fpsCount = 0, fps = 0;
  function figures(s) {
    const el = $('koma-figures');
    if (!s) { el.textContent = ''; return; }
    const st = s.stats || {};
    const item = (k, v) => '<span>' + k + ' <b>' + v + '</b></span>';
    const lat = st.latency_p50_us == null ? '–' : st.latency_p50_us < 1000 ? '< ' + st.latency_p50_us + ' µs' : '< ' + (st.latency_p50_us / 1000).toFixed(1) + ' ms';
    el.innerHTML = [
      item('drawings/s', st.drawings_per_s == null ? '–' : st.drawings_per_s.toFixed(1)),
      item('D', (st.delay_ms == null ? s.info.delay_ms : st.delay_ms).toFixed(0) + ' ms'),
      item('latency p50', lat),
      item('frames in', st.frames_in == null ? '–' : st.frames_in),
      item('lost', st.frames_lost == null ? '–' : st.frames_lost),
      item('drawings', st.drawings == null ? '–' : st.drawings),
      item('page dropped', st.web_dropped == null ? '–' : st.web_dropped),
      item('source', s.info.fps.toFixed(0) + ' fps, ' + s.info.joints.length + ' joints'),
    ].join('');
  }

  function frame(now) {
    frames++; fpsCount++;
    if (now - fpsAt >= 1000) { fps = fpsCount * 1000 / (now - fpsAt); fpsAt = now; fpsCount = 0; }
    const s = streams.get(current);
    if (offline && s && playing && playFrom) {
      let f = Math.round(playFrom[1] + (now - playFrom[0]) / 1000 / s.ft);
      if (f >= s.lastF) { f = s.lastF; playing = false; $('koma-play').textContent = 'play'; }
      showFrame(s, f);
    }
    drawView(s);
    drawStrip(s);
    if (s && (s.raw || s.lim)) s.drawn++;
    if (frames % 10 === 1 || !s) figures(s);
    const st = $('koma-status');
    if (s) {
      st.textContent = 'stream ' + s.info.name + ': ' + s.drawn + ' frames drawn' +
        (s.stats ? ', ' + s.stats.frames_in + ' frames in' : '') + (s.ended ? ' (ended: ' + s.ended + ')' : '');
      st.dataset.stream = s.info.name;
      st.dataset.drawn = s.drawn;
    }
    const fe = $('koma-fps');
    fe.textContent = fps.toFixed(1) + ' fps in the page';
    fe.dataset.fps = fps.toFixed(2);
    fe.dataset.frames = frames;
    requestAnimationFrame(frame);
  }

  // --- where the messages come from -----------------------------------------------------
  const embedded = $('koma-data');
  if (embedded) {
    offline = true;
    $('koma-mode').textContent = 'offline take (scrub below)';
    for (const m of JSON.parse(embedded.textContent)) onMessage(m);
    refreshSelector();
  } else if (location.protocol === 'file:') {
    $('koma-mode').textContent = 'no data: open this page from koma run, or write one with koma bake --html';
  } else {
    const connect = () => {
      const ws = new WebSocket((location.protocol === 'https:' ? 'wss://' : 'ws://') + location.host + '/ws');
      ws.onopen = () => { $('koma-mode').textContent = 'live'; };
      ws.onmessage = (e) => onMessage(JSON.parse(e.data));
      ws.onclose = () => {
        $('koma-mode').textContent = 'disconnected; retrying';
        setTimeout(connect, 1000);
      };
    };
    connect();
  }
  requestAnimationFrame(frame);
})();
