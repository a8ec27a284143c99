// The guidance page: the live grid of the training episode, marks, pause/step/resume, pace.
// State arrives pushed over a WebSocket (the server sends the newest snapshot, latest wins).
"use strict";
(function () {
  const TOKEN = document.getElementById("app").dataset.token;
  const $ = (id) => document.getElementById(id);
  const grid = $("grid");
  let ws = null, shape = null, agents = [], me = null, state = null, shownAt = 0, cursor = [0, 0];
  let selected = null, cells = [];
  // for tests and the curious; `shown`: the last 500 states' times (ms since the epoch): published by
  // the server (the snapshot's `time`), received, rendered into the DOM, and the next frame painted
  window.kbsGuide = { states: 0, errors: [], acks: 0, last: null, shown: [] };
  const now = () => performance.timeOrigin + performance.now();

  function send(msg) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
  }
  function build(H, W) {
    grid.textContent = "";
    // the grid's gaps and padding (2px each) come off the room before it is shared among the cells
    grid.style.setProperty("--cell", `min(64px, calc((72vh - ${2 * (H + 1)}px) / ${H}), calc((92vw - ${2 * (W + 1)}px) / ${W}))`);
    grid.style.gridTemplateColumns = `repeat(${W}, var(--cell))`;
    cells = [];
    for (let r = 0; r < H; r++) {
      const row = [];
      for (let c = 0; c < W; c++) {
        const b = document.createElement("button");
        b.type = "button"; b.className = "cell"; b.dataset.r = r; b.dataset.c = c;
        b.setAttribute("role", "gridcell"); b.tabIndex = (r === 0 && c === 0) ? 0 : -1;
        b.setAttribute("aria-label", `cell ${r}, ${c}`);
        b.addEventListener("click", (e) => mark(r, c, e.shiftKey));
        b.addEventListener("focus", () => { cursor = [r, c]; });
        grid.appendChild(b); row.push(b);
      }
      cells.push(row);
    }
  }
  function mark(r, c, once) {
    const m = { type: "mark", cell: [r, c], once: !!once, latency_ms: Math.max(0, Math.round((performance.now() - shownAt) * 10) / 10) };
    if (state) m.shown = { episode: state.episode, t: state.t, seq: state.seq };
    send(m);
  }
  function focusCell(r, c) {
    if (!shape) return;
    r = Math.max(0, Math.min(shape[0] - 1, r)); c = Math.max(0, Math.min(shape[1] - 1, c));
    cells[cursor[0]][cursor[1]].tabIndex = -1;
    cursor = [r, c]; const b = cells[r][c]; b.tabIndex = 0; b.focus();
  }
  function select(name) {
    selected = name; send({ type: "select", agent: name });
    for (const b of $("predators").children) b.setAttribute("aria-pressed", String(b.dataset.agent === name));
  }
  function render(s) {
    state = s; shownAt = performance.now();
    window.kbsGuide.states++; window.kbsGuide.last = s;
    $("run").textContent = s.run ? `— run ${s.run}` : "";
    $("episode").textContent = s.episode; $("t").textContent = s.t;
    $("epoch").textContent = `${s.epoch} of ${s.epochs}`; $("phase").textContent = s.phase === "test" ? "test episodes (full speed)" : "training";
    $("asr").textContent = s.asr && s.asr.length ? s.asr.map((x) => `${Math.round(x * 100)}%`).join(" ") : "no test yet";
    $("sps").textContent = s.steps_per_s; $("watchers").textContent = s.watchers;
    const st = $("status");
    st.className = "status" + (s.asked ? " asked" : s.paused ? " paused" : "");
    st.textContent = s.phase === "test" ? "testing: guidance resumes with the next training episode"
      : s.asked ? `your guidance is asked for (step ${s.t}): mark cells, then Step or Resume`
      : s.paused ? `paused at episode ${s.episode}, step ${s.t}` : (s.pace ? `training at ${s.pace} steps/s` : "training at full speed");
    $("pace").value = String(s.pace); $("ask").value = String(s.ask_every);
    const mine = new Set(((s.marks || {})[me] || []).map((x) => x.join(",")));
    const sal = new Map((s.salient || []).map((x) => [x.cell.join(","), x.by]));
    const at = new Map();
    for (const [n, p] of Object.entries(s.predators || {})) at.set(p.join(","), (at.get(p.join(",")) || []).concat([n]));
    for (const [n, p] of Object.entries(s.prey || {})) at.set(p.join(","), (at.get(p.join(",")) || []).concat([n]));
    for (let r = 0; r < cells.length; r++) for (let c = 0; c < cells[r].length; c++) {
      const b = cells[r][c], k = `${r},${c}`, who = at.get(k) || [];
      b.textContent = "";
      for (const n of who) {
        const sp = document.createElement("span");
        sp.className = n.startsWith("prey") ? "prey" : "pred";
        sp.textContent = (n.startsWith("prey") ? "Q" : "P") + n.split("_")[1];
        sp.title = n; b.appendChild(sp);
      }
      b.dataset.content = who.join(" ");
      b.classList.toggle("sal", sal.has(k)); b.classList.toggle("mine", mine.has(k));
      b.classList.toggle("sel", !!selected && who.includes(selected));
      b.dataset.salient = sal.has(k) ? sal.get(k) : "";
      b.setAttribute("aria-label", `cell ${r}, ${c}` + (who.length ? `: ${who.join(", ")}` : "") + (sal.has(k) ? `, salient (marked by ${sal.get(k)})` : ""));
    }
    const opt = $("options"); opt.textContent = "";
    if (s.options) {
      const h = document.createElement("h2"); h.textContent = `${s.selected}'s options (the KBS)`; opt.appendChild(h);
      const ul = document.createElement("ul");
      for (const o of s.options) {
        const li = document.createElement("li"); li.className = o.legal ? "legal" : "illegal"; li.dataset.action = o.action;
        li.textContent = `${o.action}: ${o.legal ? "legal" : "illegal"}`;
        if (!o.legal) { const w = document.createElement("span"); w.className = "why"; w.textContent = o.why; li.appendChild(w); }
        ul.appendChild(li);
      }
      opt.appendChild(ul);
    }
    const last = $("last"); last.textContent = "";
    for (const [n, a] of Object.entries(s.last || {})) {
      const li = document.createElement("li"); li.textContent = `${n}: ${a.action} (reward ${a.reward})`; last.appendChild(li);
    }
  }
  function connect() {
    ws = new WebSocket(`ws://${location.host}/ws?token=${encodeURIComponent(TOKEN)}`);
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "hello") {
        me = m.conn; shape = m.shape; agents = m.agents; build(shape[0], shape[1]);
        const p = $("predators"); p.textContent = "";
        agents.forEach((n, i) => {
          const b = document.createElement("button"); b.type = "button"; b.dataset.agent = n;
          b.textContent = `${n} (${i + 1})`; b.setAttribute("aria-pressed", "false");
          b.addEventListener("click", () => select(n)); p.appendChild(b);
        });
        if (selected) select(selected);
        $("status").textContent = `connected as ${me}: waiting for the next training step`;
      } else if (m.type === "state") {
        const rec = { seq: m.seq, phase: m.phase, published: m.time * 1000, received: now(), rendered: null, painted: null };
        render(m);
        rec.rendered = now();
        requestAnimationFrame(() => { rec.painted = now(); });
        const shown = window.kbsGuide.shown; shown.push(rec); if (shown.length > 500) shown.shift();
      }
      else if (m.type === "error") { window.kbsGuide.errors.push(m.error); $("error").textContent = m.error; }
      else if (m.type === "ack") window.kbsGuide.acks++;
    };
    ws.onclose = () => { $("status").textContent = "disconnected: reconnecting…"; setTimeout(connect, 1000); };
  }
  $("pause").addEventListener("click", () => send({ type: "pause" }));
  $("step").addEventListener("click", () => send({ type: "step" }));
  $("resume").addEventListener("click", () => send({ type: "resume" }));
  $("pace").addEventListener("change", (e) => send({ type: "pace", steps_per_s: Number(e.target.value) }));
  $("ask").addEventListener("change", (e) => send({ type: "ask_every", steps: Number(e.target.value) }));
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "SELECT") return;
    const k = e.key, onCell = e.target.classList && e.target.classList.contains("cell");
    if (k === "p") send({ type: state && state.paused ? "resume" : "pause" });
    else if (k === "n" || k === ".") send({ type: "step" });
    else if (k === "r") send({ type: "resume" });
    else if (k === "o" && onCell) mark(cursor[0], cursor[1], true);
    else if (/^[1-9]$/.test(k) && agents[Number(k) - 1]) select(agents[Number(k) - 1]);
    else if (onCell && k.startsWith("Arrow")) {
      const d = { ArrowUp: [-1, 0], ArrowDown: [1, 0], ArrowLeft: [0, -1], ArrowRight: [0, 1] }[k];
      focusCell(cursor[0] + d[0], cursor[1] + d[1]);
    } else return;
    e.preventDefault();
  });
  connect();
})();
