"use strict";
// The episode viewer of lmmcodrive (see lmmcodrive/viewer/__init__.py): a map canvas with pan and zoom, a timeline
// at the simulation's step, layers, a click inspector, charts and the model's decisions. Data come from script
// files beside the page (LMMV.registerMap, LMMV.registerCell); nothing is fetched.
const LMMV = (() => {
  const maps = {};
  const cells = {};
  let COL = {};  // the BEV's colours (render.bev.COLOURS), from the cell's data
  let STATUS_COLOURS = [];
  const REVERSING = "#c586c0";
  const PALETTE = ["#e6194b", "#3cb44b", "#ffe119", "#4363d8", "#f58231", "#911eb4", "#46f0f0", "#f032e6",
    "#bcf60c", "#fabebe", "#008080", "#e6beff", "#9a6324", "#fffac8", "#800000", "#aaffc3"];
  const S = { cell: null, map: null, t: 0, playing: false, speed: 10, view: null, sel: null, highlight: null,
    last: null, drags: null, pending: null, errors: [] };
  const $ = (id) => document.getElementById(id);

  // -- data ------------------------------------------------------------------------------------------------------
  const TYPES = { float32: Float32Array, int16: Int16Array, uint8: Uint8Array, int32: Int32Array };
  async function decode(a) {
    // gzipped little-endian bytes in base64 -> a typed array (the browser's own inflater; nothing fetched)
    const bin = atob(a.gz);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    const buffer = await new Response(stream).arrayBuffer();
    return { data: new TYPES[a.dtype](buffer), shape: a.shape };
  }

  async function decodeAll(arrays) {
    const keys = Object.keys(arrays);
    const out = await Promise.all(keys.map((k) => decode(arrays[k])));
    return Object.fromEntries(keys.map((k, i) => [k, out[i]]));
  }

  function failed(what, err) {
    S.errors.push(`${what}: ${err}`);
    message(`could not read ${what}: ${err}`);
  }

  function registerMap(key, m) {
    decodeAll({ outline: m.outline, off: m.outline_offsets, centre: m.centre, coff: m.centre_offsets,
      junction: m.junction }).then((a) => buildMap(key, m, a), (err) => failed(`the map ${key}`, err));
  }

  function buildMap(key, m, arrays) {
    const outline = arrays.outline.data, off = arrays.off.data;
    const centre = arrays.centre.data, coff = arrays.coff.data;
    const junction = arrays.junction.data;
    const road = new Path2D(), junc = new Path2D(), lines = new Path2D();
    const marks = { solidWhite: new Path2D(), brokenWhite: new Path2D(), solidYellow: new Path2D(),
      brokenYellow: new Path2D() };
    const poly = (path, pts, a, b, reverse) => {
      for (let k = 0; k < b - a; k++) {
        const j = reverse ? b - 1 - k : a + k;
        if (k === 0) path.moveTo(pts[2 * j], pts[2 * j + 1]); else path.lineTo(pts[2 * j], pts[2 * j + 1]);
      }
    };
    for (let s = 0; s < junction.length; s++) {
      const a = off[s], b = off[s + 1], half = a + (b - a) / 2;
      const p = junction[s] ? junc : road;
      poly(p, outline, a, b, false);
      p.closePath();
      if (!junction[s]) {
        [[a, half, false], [half, b, true]].forEach(([u, v, rev], side) => {
          const [type, colour] = m.marks[s][side];
          if (!type || type === "NONE" || type === "none") return;
          const broken = /^Broken/.test(type);
          const yellow = colour === "Yellow";
          poly(marks[(broken ? "broken" : "solid") + (yellow ? "Yellow" : "White")], outline, u, v, rev);
        });
      }
      poly(lines, centre, coff[s], coff[s + 1], false);
    }
    maps[key] = { name: m.name, bounds: m.bounds, road, junc, lines, marks };
    if (S.pending && S.pending.map === key) tryShow();
  }

  function registerCell(name, d) {
    decodeAll(d.arrays).then((a) => buildCell(name, d.meta, a), (err) => failed(`the episode ${name}`, err));
  }

  function buildCell(name, m, a) {
    const F = a.time.shape[0], N = m.vehicle_ids.length;
    const K = a.plan.shape[0], P = a.plan.shape[2], R = a.request_ids.shape[1];
    const followStart = new Int32Array(K + 1);
    for (let r = 0; r < K; r++) followStart[r + 1] = followStart[r] + a.follow_count.data[r];
    const times = a.time.data;
    const served = new Float32Array(F), pending = new Float32Array(F);
    const drops = m.requests.map((q) => q.dropoff_time).filter((v) => !isNaN(v)).sort((x, y) => x - y);
    let j = 0;
    for (let f = 0; f < F; f++) {
      while (j < drops.length && drops[j] <= times[f] + 1e-6) j++;
      served[f] = j;
      let p = 0;
      for (let q = 0; q < R; q++) if (a.request_ids.data[f * R + q] >= 0) p++;
      pending[f] = p;
    }
    const routes = Array.from({ length: N }, () => []);
    const rs = a.route_start.data;
    for (let k = 0, off = 0; k < a.route_start.shape[0]; k++) {
      routes[rs[3 * k + 1]].push({ round: rs[3 * k], off, n: rs[3 * k + 2] });
      off += rs[3 * k + 2];
    }
    cells[name] = { name, meta: m, a, F, N, K, P, R, times, followStart, served, pending, routes };
    if (S.pending && S.pending.cell === name) tryShow();
  }

  // -- loading ---------------------------------------------------------------------------------------------------
  function load(entry) {
    S.pending = entry;
    message(`loading ${entry.cell} …`);
    const need = [];
    if (!maps[entry.map]) need.push(entry.map_js);
    if (!cells[entry.cell]) need.push(entry.cell_js);
    if (!need.length) return tryShow();
    for (const src of need) {
      const s = document.createElement("script");
      s.src = src;
      s.onerror = () => message(`could not load ${src} (written by 'lmmcodrive view' beside viewer.html)`);
      document.body.appendChild(s);
    }
  }

  function tryShow() {
    const e = S.pending;
    if (!e || !maps[e.map] || !cells[e.cell]) return;
    S.pending = null;
    S.cell = cells[e.cell];
    S.map = maps[e.map];
    COL = S.cell.meta.colours;
    STATUS_COLOURS = [COL.free, COL.assigned, COL.occupied];
    S.sel = null;
    S.highlight = null;
    S.t = S.cell.times[0];
    const scrub = $("scrub");
    scrub.max = String(Math.round((S.cell.times[S.cell.F - 1] - S.cell.times[0]) / S.cell.meta.dt));
    scrub.value = "0";
    fit();
    decisionsList();
    collisionsList();
    legend();
    message("");
    $("info").textContent = "click a car or a request";
    draw();
  }

  function message(text) {
    const box = $("message");
    box.textContent = text;
    box.style.display = text ? "block" : "none";
  }

  // -- view ------------------------------------------------------------------------------------------------------
  function resize() {
    const c = $("map");
    const r = c.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    c.width = Math.max(1, Math.round(r.width * dpr));
    c.height = Math.max(1, Math.round(r.height * dpr));
    for (const id of ["chart-served", "chart-planner", "chart-groups", "chart-gap"]) {
      const k = $(id), q = k.getBoundingClientRect();
      k.width = Math.max(1, Math.round(q.width * dpr));
      k.height = Math.max(1, Math.round(q.height * dpr));
    }
  }

  function fit() {
    const c = $("map");
    const [x0, y0, x1, y1] = S.map.bounds;
    const scale = 0.95 * Math.min(c.width / Math.max(x1 - x0, 1), c.height / Math.max(y1 - y0, 1));
    S.view = { scale, cx: (x0 + x1) / 2, cy: (y0 + y1) / 2 };
  }

  function toScreen(x, y) {
    const c = $("map"), v = S.view;
    return [c.width / 2 + (x - v.cx) * v.scale, c.height / 2 - (y - v.cy) * v.scale];
  }

  function toWorld(px, py) {
    const c = $("map"), v = S.view;
    return [v.cx + (px - c.width / 2) / v.scale, v.cy - (py - c.height / 2) / v.scale];
  }

  // -- the scene at time t ---------------------------------------------------------------------------------------
  function frameAt(t) {
    const times = S.cell.times;
    let lo = 0, hi = S.cell.F - 1;
    if (t >= times[hi]) return [hi, 0];
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (times[mid] <= t) lo = mid; else hi = mid;
    }
    const span = times[lo + 1] - times[lo];
    return [lo, span > 0 ? (t - times[lo]) / span : 0];
  }

  function pose(f, alpha, i) {
    const c = S.cell, x = c.a.x.data, N = c.N;
    const p = (f * N + i) * 4;
    if (alpha <= 0 || f + 1 >= c.F) return [x[p], x[p + 1], x[p + 2], x[p + 3]];
    const q = ((f + 1) * N + i) * 4;
    let dyaw = x[q + 2] - x[p + 2];
    dyaw = Math.atan2(Math.sin(dyaw), Math.cos(dyaw));
    return [x[p] + alpha * (x[q] - x[p]), x[p + 1] + alpha * (x[q + 1] - x[p + 1]), x[p + 2] + alpha * dyaw,
      x[p + 3] + alpha * (x[q + 3] - x[p + 3])];
  }

  function corners(xs, grow = 1) {
    // the footprint's corners; ``grow`` enlarges it about its centre (to stay visible when zoomed far out)
    const [L0, W0, off] = S.cell.meta.footprint;
    const L = L0 * grow, W = W0 * grow;
    const [x, y, yaw] = xs;
    const c = Math.cos(yaw), s = Math.sin(yaw);
    const cx = x + off * c, cy = y + off * s;
    return [[L / 2, W / 2], [L / 2, -W / 2], [-L / 2, -W / 2], [-L / 2, W / 2]].map(([u, w]) =>
      [cx + u * c - w * s, cy + u * s + w * c]);
  }

  function centre(xs) {
    const off = S.cell.meta.footprint[2];
    return [xs[0] + off * Math.cos(xs[2]), xs[1] + off * Math.sin(xs[2])];
  }

  const layer = (name) => $("layer-" + name).checked;

  // -- drawing ---------------------------------------------------------------------------------------------------
  function draw() {
    if (!S.cell) return;
    const c = $("map"), g = c.getContext("2d"), v = S.view, cell = S.cell, m = cell.meta, N = cell.N;
    const [f, alpha] = frameAt(S.t);
    const r = Math.min(f, cell.K - 1);
    const px = 1 / v.scale;
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.fillStyle = COL.background;
    g.fillRect(0, 0, c.width, c.height);
    g.setTransform(v.scale, 0, 0, -v.scale, c.width / 2 - v.cx * v.scale, c.height / 2 + v.cy * v.scale);
    g.fillStyle = COL.road;
    g.fill(S.map.road);
    g.fillStyle = COL.junction;
    g.fill(S.map.junc);
    g.lineWidth = Math.max(0.12, 1.2 * px);
    const mk = S.map.marks;
    g.setLineDash([]);
    g.strokeStyle = COL.white;
    g.stroke(mk.solidWhite);
    g.strokeStyle = COL.yellow;
    g.stroke(mk.solidYellow);
    g.setLineDash([3, 3]);
    g.strokeStyle = COL.white;
    g.stroke(mk.brokenWhite);
    g.strokeStyle = COL.yellow;
    g.stroke(mk.brokenYellow);
    g.setLineDash([]);
    g.lineWidth = px;
    g.strokeStyle = "rgba(255,255,255,0.12)";
    g.stroke(S.map.lines);

    const poses = [];
    for (let i = 0; i < N; i++) poses.push(pose(f, alpha, i));
    const flags = r >= 0 ? cell.a.flags.data.subarray(r * N, (r + 1) * N) : new Uint8Array(N);
    const group = r >= 0 ? cell.a.group.data.subarray(r * N, (r + 1) * N) : new Int16Array(N).fill(-1);
    const status = cell.a.status.data.subarray(f * N, (f + 1) * N);
    const hl = S.highlight || { V: new Set(), R: new Set() };

    if (layer("requests")) drawRequests(g, f, px, hl, poses, status);
    if (S.sel && S.sel.kind === "V") {
      const route = routeAt(S.sel.index, r);
      if (route) {
        const xy = cell.a.route_xy.data;
        g.strokeStyle = "#00e5ff";
        g.lineWidth = 3 * px;
        g.setLineDash([8 * px, 5 * px]);
        g.beginPath();
        for (let k = 0; k < route.n; k++) {
          const j = 2 * (route.off + k);
          if (k === 0) g.moveTo(xy[j], xy[j + 1]); else g.lineTo(xy[j], xy[j + 1]);
        }
        g.stroke();
        g.setLineDash([]);
      }
    }
    if (layer("plans") && r >= 0) {
      const P = cell.P, plan = cell.a.plan.data;
      g.lineWidth = 2 * px;
      for (let i = 0; i < N; i++) {
        const base = (r * N + i) * P * 2;
        if (isNaN(plan[base])) continue;
        g.strokeStyle = group[i] >= 0 && layer("groups") ? PALETTE[group[i] % PALETTE.length] : "rgba(255,255,255,0.55)";
        g.beginPath();
        for (let k = 0; k < P; k++) {
          const xx = plan[base + 2 * k], yy = plan[base + 2 * k + 1];
          if (k === 0) g.moveTo(xx, yy); else g.lineTo(xx, yy);
        }
        g.stroke();
      }
    }
    if (layer("groups")) {
      g.lineWidth = 3 * px;
      for (let i = 0; i < N; i++) {
        if (group[i] < 0) continue;
        const [cx, cy] = centre(poses[i]);
        g.strokeStyle = PALETTE[group[i] % PALETTE.length];
        g.beginPath();
        g.arc(cx, cy, 0.75 * m.footprint[0], 0, 2 * Math.PI);
        g.stroke();
      }
    }
    if (layer("pairs") && r >= 0) {
      const fol = cell.a.follow.data;
      g.strokeStyle = "#9cdcfe";
      g.lineWidth = 1.5 * px;
      for (let k = cell.followStart[r]; k < cell.followStart[r + 1]; k++) {
        const a = centre(poses[fol[2 * k]]), b = centre(poses[fol[2 * k + 1]]);
        arrow(g, a, b, 1.5);
      }
    }
    if (layer("knots")) drawKnots(g, f, poses, px);
    // cars: drawn at least about 8 pixels long, however far out the view is
    const grow = Math.max(1, 8 / (m.footprint[0] * v.scale));
    for (let i = 0; i < N; i++) {
      const pts = corners(poses[i], grow);
      g.beginPath();
      pts.forEach(([x, y], k) => (k ? g.lineTo(x, y) : g.moveTo(x, y)));
      g.closePath();
      g.fillStyle = flags[i] & 2 ? REVERSING : STATUS_COLOURS[status[i]] || "#999";
      g.fill();
      if (S.sel && S.sel.kind === "V" && S.sel.index === i || hl.V.has(m.vehicle_ids[i])) {
        g.lineWidth = 3 * px;
        g.strokeStyle = S.sel && S.sel.index === i && S.sel.kind === "V" ? "#ffffff" : "#ff40ff";
        g.stroke();
      }
      if (layer("holds") && flags[i] & 1) {
        const [x, y, yaw] = poses[i];
        const L = m.footprint[0], W = m.footprint[1], off = m.footprint[2];
        const fx = x + (off + L / 2 + 0.6) * Math.cos(yaw), fy = y + (off + L / 2 + 0.6) * Math.sin(yaw);
        g.strokeStyle = "#ff3030";
        g.lineWidth = 0.5;
        g.beginPath();
        g.moveTo(fx - (W / 2) * Math.sin(yaw), fy + (W / 2) * Math.cos(yaw));
        g.lineTo(fx + (W / 2) * Math.sin(yaw), fy - (W / 2) * Math.cos(yaw));
        g.stroke();
      }
    }
    if (layer("collisions")) drawCollisions(g, px);
    // labels in screen space
    g.setTransform(1, 0, 0, 1, 0, 0);
    if (layer("ids") && v.scale > 1.2) {
      g.font = `${Math.round(11 * (window.devicePixelRatio || 1))}px system-ui, sans-serif`;
      g.fillStyle = "#fff";
      g.textAlign = "center";
      for (let i = 0; i < N; i++) {
        const [sx, sy] = toScreen(...centre(poses[i]));
        g.fillText("V" + m.vehicle_ids[i], sx, sy - 0.6 * m.footprint[0] * v.scale - 3);
      }
    }
    if (layer("requests") && v.scale > 1.2) drawRequestLabels(g, f);
    $("clock").textContent = `t = ${S.t.toFixed(1)} s`;
    drawCharts(f);
    S.last = { f, alpha, r, poses };
    S.drawn = (S.drawn || 0) + 1;
  }

  function routeAt(i, r) {
    // the route vehicle i drives in round r: the last one kept at or before it
    let out = null;
    for (const q of S.cell.routes[i]) if (q.round <= Math.max(r, 0)) out = q;
    return out;
  }

  function arrow(g, a, b, head) {
    const dx = b[0] - a[0], dy = b[1] - a[1], d = Math.hypot(dx, dy) || 1;
    g.beginPath();
    g.moveTo(a[0], a[1]);
    g.lineTo(b[0], b[1]);
    const ux = dx / d, uy = dy / d;
    g.moveTo(b[0], b[1]);
    g.lineTo(b[0] - head * (ux - 0.5 * uy), b[1] - head * (uy + 0.5 * ux));
    g.moveTo(b[0], b[1]);
    g.lineTo(b[0] - head * (ux + 0.5 * uy), b[1] - head * (uy - 0.5 * ux));
    g.stroke();
  }

  function pendingAt(f) {
    const c = S.cell, R = c.R, out = [];
    for (let q = 0; q < R; q++) {
      const id = c.a.request_ids.data[f * R + q];
      if (id < 0) continue;
      out.push({ id, x: c.a.request_xy.data[(f * R + q) * 2], y: c.a.request_xy.data[(f * R + q) * 2 + 1],
        wait: c.a.request_wait.data[f * R + q] + (S.t - c.times[f]) });
    }
    return out;
  }

  function drawRequests(g, f, px, hl, poses, status) {
    const c = S.cell, N = c.N, tgt = c.a.target_xy.data, dst = c.a.destination_xy.data;
    g.lineWidth = 1.5 * px;
    g.setLineDash([4 * px, 3 * px]);
    for (let i = 0; i < N; i++) {
      const p = (f * N + i) * 2;
      const [cx, cy] = centre(poses[i]);
      if (!isNaN(tgt[p])) {
        g.strokeStyle = COL.assigned;
        g.beginPath(); g.moveTo(cx, cy); g.lineTo(tgt[p], tgt[p + 1]); g.stroke();
        g.beginPath(); g.arc(tgt[p], tgt[p + 1], 2.2, 0, 2 * Math.PI); g.stroke();
      }
      if (!isNaN(dst[p])) {
        g.strokeStyle = COL.destination;
        g.beginPath(); g.moveTo(cx, cy); g.lineTo(dst[p], dst[p + 1]); g.stroke();
        g.beginPath();
        g.moveTo(dst[p], dst[p + 1] + 2.5); g.lineTo(dst[p] + 2.5, dst[p + 1]);
        g.lineTo(dst[p], dst[p + 1] - 2.5); g.lineTo(dst[p] - 2.5, dst[p + 1]); g.closePath();
        g.stroke();
      }
    }
    g.setLineDash([]);
    for (const q of pendingAt(f)) {
      g.fillStyle = hl.R.has(q.id) || (S.sel && S.sel.kind === "R" && S.sel.id === q.id) ? "#ffffff" : COL.request;
      g.beginPath();
      g.arc(q.x, q.y, 1.8, 0, 2 * Math.PI);
      g.fill();
    }
  }

  function drawRequestLabels(g, f) {
    g.font = `${Math.round(10 * (window.devicePixelRatio || 1))}px system-ui, sans-serif`;
    g.fillStyle = "#ffb4a8";
    g.textAlign = "left";
    for (const q of pendingAt(f)) {
      const [sx, sy] = toScreen(q.x, q.y);
      g.fillText(`R${q.id} ${Math.round(q.wait)}s`, sx + 5, sy - 4);
    }
  }

  function drawKnots(g, f, poses, px) {
    const c = S.cell, N = c.N, knot = c.a.knot.data.subarray(f * N, (f + 1) * N);
    const byKnot = new Map();
    for (let i = 0; i < N; i++) if (knot[i] >= 0) (byKnot.get(knot[i]) || byKnot.set(knot[i], []).get(knot[i])).push(i);
    g.strokeStyle = "#ff5252";
    g.lineWidth = 2 * px;
    g.setLineDash([5 * px, 4 * px]);
    for (const members of byKnot.values()) {
      const pts = members.map((i) => centre(poses[i]));
      const mx = pts.reduce((s, p) => s + p[0], 0) / pts.length, my = pts.reduce((s, p) => s + p[1], 0) / pts.length;
      const rad = Math.max(...pts.map((p) => Math.hypot(p[0] - mx, p[1] - my))) + c.meta.footprint[0];
      g.beginPath();
      g.arc(mx, my, rad, 0, 2 * Math.PI);
      g.stroke();
    }
    g.setLineDash([]);
  }

  function collisionPoint(k) {
    const c = S.cell, col = c.a.collisions.data;
    const t = col[3 * k], a = c.meta.vehicle_ids.indexOf(col[3 * k + 1]), b = c.meta.vehicle_ids.indexOf(col[3 * k + 2]);
    const [f, alpha] = frameAt(t);
    const pa = centre(pose(f, alpha, a)), pb = centre(pose(f, alpha, b));
    return [t, (pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2];
  }

  function drawCollisions(g, px) {
    const n = S.cell.a.collisions.shape[0];
    g.strokeStyle = "#ff1744";
    g.lineWidth = 3 * px;
    for (let k = 0; k < n; k++) {
      const [t, x, y] = collisionPoint(k);
      if (Math.abs(t - S.t) > 5) continue;
      const s = 3;
      g.beginPath();
      g.moveTo(x - s, y - s); g.lineTo(x + s, y + s);
      g.moveTo(x - s, y + s); g.lineTo(x + s, y - s);
      g.stroke();
    }
  }

  // -- charts ----------------------------------------------------------------------------------------------------
  function chart(id, t, series, label) {
    const c = $(id), g = c.getContext("2d"), W = c.width, H = c.height;
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.fillStyle = "#1b1b1b";
    g.fillRect(0, 0, W, H);
    const t0 = S.cell.times[0], t1 = S.cell.times[S.cell.F - 1] || 1;
    let ymax = 1e-9;
    for (const s of series) for (const v of s.y) if (isFinite(v) && v > ymax) ymax = v;
    const X = (tt) => ((tt - t0) / Math.max(t1 - t0, 1e-9)) * (W - 8) + 4;
    const Y = (v) => H - 4 - (v / ymax) * (H - 22);
    for (const s of series) {
      g.strokeStyle = s.colour;
      g.lineWidth = 1.5;
      g.beginPath();
      let moved = false;
      for (let k = 0; k < s.y.length; k++) {
        if (!isFinite(s.y[k])) continue;
        if (!moved) { g.moveTo(X(s.t[k]), Y(s.y[k])); moved = true; } else g.lineTo(X(s.t[k]), Y(s.y[k]));
      }
      g.stroke();
    }
    g.fillStyle = "#bbb";
    g.font = `${Math.round(10 * (window.devicePixelRatio || 1))}px system-ui, sans-serif`;
    g.textAlign = "left";
    g.fillText(`${label} (max ${ymax.toFixed(ymax < 10 ? 1 : 0)})`, 4, 12 * (window.devicePixelRatio || 1));
    g.strokeStyle = "#fff";
    g.beginPath();
    g.moveTo(X(t), 0);
    g.lineTo(X(t), H);
    g.stroke();
  }

  function drawCharts() {
    const c = S.cell, r = c.meta.rounds;
    chart("chart-served", S.t, [{ t: c.times, y: c.served, colour: COL.free }, { t: c.times, y: c.pending, colour: COL.request }],
      "served / pending");
    chart("chart-planner", S.t, [{ t: r.time, y: r.planner_s.map((v) => 1000 * v), colour: "#9cdcfe" }], "planner ms");
    chart("chart-groups", S.t, [{ t: r.time, y: r.max_group, colour: "#ffe119" }, { t: r.time, y: r.groups, colour: "#c586c0" }],
      "largest group / groups");
    chart("chart-gap", S.t, [{ t: r.time, y: r.min_gap, colour: "#ff9800" }], "smallest gap m");
  }

  // -- lists and the inspector -----------------------------------------------------------------------------------
  function legend() {
    const items = [["free", COL.free], ["assigned", COL.assigned], ["occupied", COL.occupied], ["reversing", REVERSING],
      ["request", COL.request], ["destination", COL.destination]];
    $("legend").innerHTML = "";
    for (const [name, colour] of items) {
      const span = document.createElement("span");
      const i = document.createElement("i");
      i.style.background = colour;
      span.appendChild(i);
      span.appendChild(document.createTextNode(name));
      $("legend").appendChild(span);
    }
  }

  function ids(decision) {
    const text = JSON.stringify(decision || "");
    const V = new Set([...text.matchAll(/V(\d+)/g)].map((x) => +x[1]));
    const R = new Set([...text.matchAll(/R(\d+)/g)].map((x) => +x[1]));
    return { V, R };
  }

  function decisionsList() {
    const box = $("decisions");
    box.innerHTML = "";
    const list = S.cell.meta.decisions;
    if (!list.length) box.textContent = "none in this episode";
    list.forEach((d, k) => {
      const div = document.createElement("div");
      div.className = "decision" + (d.fallback ? " fallback" : "");
      div.dataset.index = String(k);
      const head = `t = ${d.time.toFixed(1)} s · ${d.kind} · ${d.model || ""}` + (d.fallback ? ` · fallback: ${d.fallback}` : "");
      const body = [head];
      if (d.reasoning) body.push("reasoning: " + d.reasoning.slice(0, 300));
      if (d.decision != null) body.push("decision: " + JSON.stringify(d.decision).slice(0, 300));
      if (d.errors.length) body.push("errors: " + d.errors.join("; ").slice(0, 300));
      if (d.retrieved.length) body.push("retrieved memories: " + d.retrieved.join(", "));
      div.textContent = body.join("\n");
      div.style.whiteSpace = "pre-wrap";
      for (const src of d.images.slice(0, 2)) {
        const img = document.createElement("img");
        img.loading = "lazy";
        img.src = src;
        img.alt = "image shown to the model";
        div.appendChild(img);
      }
      div.addEventListener("click", () => {
        S.highlight = ids(d.decision);
        seek(d.time);
      });
      box.appendChild(div);
    });
  }

  function collisionsList() {
    const box = $("jumps");
    box.innerHTML = "";
    const col = S.cell.a.collisions.data, n = S.cell.a.collisions.shape[0];
    if (!n) box.textContent = "none";
    for (let k = 0; k < n; k++) {
      const div = document.createElement("div");
      div.textContent = `t = ${col[3 * k].toFixed(1)} s: V${col[3 * k + 1]} and V${col[3 * k + 2]}`;
      div.addEventListener("click", () => {
        S.highlight = { V: new Set([col[3 * k + 1], col[3 * k + 2]]), R: new Set() };
        seek(Math.max(S.cell.times[0], col[3 * k] - 2));
      });
      box.appendChild(div);
    }
  }

  function routeText(i, r) {
    const q = routeAt(i, r);
    if (!q) return "none";
    const xy = S.cell.a.route_xy.data;
    let len = 0;
    for (let k = 1; k < q.n; k++) {
      const j = 2 * (q.off + k);
      len += Math.hypot(xy[j] - xy[j - 2], xy[j + 1] - xy[j - 1]);
    }
    const end = 2 * (q.off + q.n - 1);
    return `${len.toFixed(0)} m to (${xy[end].toFixed(1)}, ${xy[end + 1].toFixed(1)}), drawn dashed in cyan`;
  }

  function groupSolve(i, r) {
    // the ADMM solve of vehicle i's group in round r: its outer iterations and status
    if (r < 0) return "its group's solve: none yet";
    const c = S.cell, it = c.a.solve_iter.data[r * c.N + i], st = c.a.solve_status.data[r * c.N + i];
    if (st < 0) return "its group's solve: planned alone (iLQR)";
    return `its group's solve: ${it} outer iterations, ${c.meta.solve_status_names[st]}`;
  }

  const fmt = (v) => (isNaN(v) ? "—" : v.toFixed(1) + " s");

  function roundRow(t) {
    const r = S.cell.meta.rounds;
    for (let k = 0; k < r.time.length; k++) if (r.time[k] > t + 1e-6) return k;
    return r.time.length - 1;
  }

  function inspect() {
    if (!S.sel || !S.last) return;
    const c = S.cell, m = c.meta, t = S.t;
    if (S.sel.kind === "V") {
      const i = S.sel.index, id = m.vehicle_ids[i], xs = S.last.poses[i];
      const st = c.a.status.data[S.last.f * c.N + i];
      const reqs = m.requests.filter((q) => q.vehicle === id);
      const task = reqs.find((q) => q.assign_time <= t + 1e-6 && !(q.dropoff_time <= t));
      let taskText = "cruising (free)";
      if (task) taskText = !(task.pickup_time <= t) ? `to pick up R${task.id}` : `carrying R${task.id} to its drop-off`;
      const r = S.last.r;
      const group = r >= 0 ? c.a.group.data[r * c.N + i] : -1;
      const size = group >= 0 ? Array.from(c.a.group.data.subarray(r * c.N, (r + 1) * c.N)).filter((g) => g === group).length : 1;
      const flags = r >= 0 ? c.a.flags.data[r * c.N + i] : 0;
      const knot = c.a.knot.data[S.last.f * c.N + i];
      const k = roundRow(t), rr = m.rounds;
      const lines = [
        `V${id}  ${m.status_names[st] || st}${flags & 2 ? ", backing off" : ""}`,
        `task: ${taskText}`,
        `speed ${xs[3].toFixed(1)} m/s at (${xs[0].toFixed(1)}, ${xs[1].toFixed(1)})`,
        `route: ${routeText(i, S.last.r)}`,
        `group: ${group >= 0 ? `${group} (${size} cars)` : "planned alone"}${flags & 1 ? "; held by a gate" : ""}` +
          (knot >= 0 ? `; in knot ${knot}` : ""),
        groupSolve(i, r),
        `round at ${fmt(rr.time[k])}: planner ${(1000 * rr.planner_s[k]).toFixed(1)} ms, ${rr.iterations[k]} iterations` +
          `, ${rr.failed_solves[k]} failed, ${rr.retries[k]} retried`,
        "history:",
        ...reqs.map((q) => `  R${q.id}: assigned ${fmt(q.assign_time)}, picked up ${fmt(q.pickup_time)}, delivered ${fmt(q.dropoff_time)}`),
      ];
      $("info").textContent = lines.join("\n");
    } else {
      const q = m.requests.find((x) => x.id === S.sel.id);
      if (!q) return;
      $("info").textContent = [
        `R${q.id}`,
        `requested ${fmt(q.time)} at (${q.origin_x.toFixed(1)}, ${q.origin_y.toFixed(1)})`,
        `destination (${q.destination_x.toFixed(1)}, ${q.destination_y.toFixed(1)})`,
        `assigned ${fmt(q.assign_time)}${q.vehicle >= 0 ? ` to V${q.vehicle}` : ""}`,
        `picked up ${fmt(q.pickup_time)}`,
        `delivered ${fmt(q.dropoff_time)}`,
        `waited ${isNaN(q.pickup_time) ? "—" : (q.pickup_time - q.time).toFixed(1) + " s"}`,
      ].join("\n");
    }
  }

  function pick(px, py) {
    const [wx, wy] = toWorld(px, py);
    const c = S.cell;
    let best = null, bestD = 3.0;
    for (let i = 0; i < c.N; i++) {
      const [cx, cy] = centre(S.last.poses[i]);
      const d = Math.hypot(cx - wx, cy - wy) - c.meta.footprint[0] / 2;
      if (d < bestD) { bestD = d; best = { kind: "V", index: i, id: c.meta.vehicle_ids[i] }; }
    }
    if (!best && layer("requests")) {
      for (const q of pendingAt(S.last.f)) {
        const d = Math.hypot(q.x - wx, q.y - wy);
        if (d < bestD) { bestD = d; best = { kind: "R", id: q.id }; }
      }
    }
    S.sel = best;
    if (!best) $("info").textContent = "click a car or a request";
    draw();
    inspect();
  }

  // -- time ------------------------------------------------------------------------------------------------------
  function seek(t) {
    const c = S.cell;
    S.t = Math.min(Math.max(t, c.times[0]), c.times[c.F - 1]);
    $("scrub").value = String(Math.round((S.t - c.times[0]) / c.meta.dt));
    draw();
    inspect();
  }

  let lastTick = null;
  function tick(now) {
    if (!S.playing) { lastTick = null; return; }
    if (lastTick !== null) {
      const dt = ((now - lastTick) / 1000) * S.speed;
      const c = S.cell;
      const step = c.meta.dt;
      seek(Math.round((S.t + dt) / step) * step);
      if (S.t >= c.times[c.F - 1]) { S.playing = false; $("play").textContent = "▶"; }
    }
    lastTick = now;
    requestAnimationFrame(tick);
  }

  function play(on) {
    S.playing = on === undefined ? !S.playing : on;
    $("play").textContent = S.playing ? "⏸" : "▶";
    if (S.playing) requestAnimationFrame(tick);
  }

  // -- wiring ----------------------------------------------------------------------------------------------------
  function init() {
    window.addEventListener("error", (e) => S.errors.push(String(e.message)));
    resize();
    const sel = $("cell");
    for (const e of LMMV_CELLS) {
      const o = document.createElement("option");
      o.value = e.cell;
      o.textContent = e.label;
      sel.appendChild(o);
    }
    sel.addEventListener("change", () => {
      location.hash = "cell=" + encodeURIComponent(sel.value);
    });
    window.addEventListener("hashchange", fromHash);
    $("play").addEventListener("click", () => play());
    $("speed").addEventListener("change", (e) => (S.speed = +e.target.value));
    S.speed = +$("speed").value;
    $("scrub").addEventListener("input", (e) => S.cell && seek(S.cell.times[0] + +e.target.value * S.cell.meta.dt));
    document.querySelectorAll("input[type=checkbox]").forEach((b) => b.addEventListener("change", draw));
    const c = $("map");
    c.addEventListener("mousedown", (e) => (S.drags = { x: e.clientX, y: e.clientY, moved: 0 }));
    window.addEventListener("mousemove", (e) => {
      if (!S.drags || !S.view) return;
      const dpr = window.devicePixelRatio || 1;
      const dx = (e.clientX - S.drags.x) * dpr, dy = (e.clientY - S.drags.y) * dpr;
      S.drags.moved += Math.abs(dx) + Math.abs(dy);
      S.drags.x = e.clientX;
      S.drags.y = e.clientY;
      if (S.drags.moved > 4) {
        S.view.cx -= dx / S.view.scale;
        S.view.cy += dy / S.view.scale;
        draw();
      }
    });
    window.addEventListener("mouseup", (e) => {
      if (S.drags && S.drags.moved <= 4 && S.cell && e.target === c) {
        const r = c.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
        pick((e.clientX - r.left) * dpr, (e.clientY - r.top) * dpr);
      }
      S.drags = null;
    });
    c.addEventListener("wheel", (e) => {
      if (!S.view) return;
      e.preventDefault();
      const r = c.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
      const [wx, wy] = toWorld((e.clientX - r.left) * dpr, (e.clientY - r.top) * dpr);
      const k = Math.exp(-e.deltaY * 0.0015);
      S.view.scale *= k;
      S.view.cx = wx - (wx - S.view.cx) / k;
      S.view.cy = wy - (wy - S.view.cy) / k;
      draw();
    }, { passive: false });
    for (const id of ["chart-served", "chart-planner", "chart-groups", "chart-gap"]) {
      $(id).addEventListener("click", (e) => {
        if (!S.cell) return;
        const r = e.target.getBoundingClientRect();
        const u = (e.clientX - r.left - 4) / Math.max(r.width - 8, 1);
        const t0 = S.cell.times[0], t1 = S.cell.times[S.cell.F - 1];
        seek(t0 + u * (t1 - t0));
      });
    }
    window.addEventListener("keydown", (e) => {
      if (e.key === " " && e.target.tagName !== "SELECT") { e.preventDefault(); play(); }
    });
    window.addEventListener("resize", () => { resize(); if (S.cell) draw(); });
    fromHash();
  }

  function fromHash() {
    const m = /cell=([^&]+)/.exec(location.hash);
    const name = m ? decodeURIComponent(m[1]) : location.hash.replace(/^#/, "");
    const entry = LMMV_CELLS.find((e) => e.cell === name) || LMMV_CELLS[0];
    if (!entry) { message("no recorded cell"); return; }
    $("cell").value = entry.cell;
    if (!S.cell || S.cell.name !== entry.cell) load(entry);
  }

  // -- for tests and the benchmark -------------------------------------------------------------------------------
  function state() {
    return { cell: S.cell && S.cell.name, t: S.t, frame: S.last && S.last.f, selected: S.sel, errors: S.errors,
      vehicles: S.cell ? S.cell.N : 0, ready: !!S.cell, drawn: S.drawn || 0 };
  }

  function screenOf(vehicleId) {
    const i = S.cell.meta.vehicle_ids.indexOf(vehicleId);
    const [sx, sy] = toScreen(...centre(S.last.poses[i]));
    const dpr = window.devicePixelRatio || 1;
    return [sx / dpr, sy / dpr];
  }

  function zoomTo(x, y, scale) {
    S.view = { scale, cx: x, cy: y };
    draw();
  }

  function zoomFleet() {
    // a view of the cars' centre at 4 pixels per metre
    const p = S.last.poses;
    const cx = p.reduce((s, q) => s + q[0], 0) / p.length, cy = p.reduce((s, q) => s + q[1], 0) / p.length;
    zoomTo(cx, cy, 4 * (window.devicePixelRatio || 1));
  }

  function bench(frames) {
    // draws `frames` frames one after another across the episode; the time each took
    const c = S.cell, t0 = c.times[0], t1 = c.times[c.F - 1], spent = [];
    for (let k = 0; k < frames; k++) {
      S.t = t0 + ((t1 - t0) * k) / frames;
      const a = performance.now();
      draw();
      spent.push(performance.now() - a);
    }
    spent.sort((x, y) => x - y);
    const mean = spent.reduce((s, v) => s + v, 0) / frames;
    return { frames, mean_ms: mean, median_ms: spent[frames >> 1], p90_ms: spent[Math.floor(frames * 0.9)],
      fps: 1000 / mean };
  }

  window.addEventListener("DOMContentLoaded", init);
  return { registerMap, registerCell, state, screenOf, seek, zoomTo, zoomFleet, bench, play };
})();
