// mmkuka emulator web view. Plain JavaScript, no library, no build step.
//
// The page keeps one EventSource on /events: a "snapshot" draws everything from
// nothing (on connect and whenever the server resynchronises the page), an "update"
// brings what changed, "view" inside an update switches to the part data view (a
// robot sent 805), "behind" says this page fell behind and a snapshot follows.
// Control goes through the JSON API (/api/...), with the token when one is needed.
"use strict";

(() => {
  const TOKEN_HEADER = "X-Mmkuka-Token";
  const LOG_LIMIT = 300; // exchanges kept (two rows each)
  const SAMPLES = 120; // latency samples per command
  const SHORT = {
    MSR_SW_PROJ: "switch project",
    MSR_Start_Measure: "start measure",
    MSR_Measure_Feature: "measure feature",
    MSR_End_Measure: "end measure",
    MSR_Set_Piece_Info: "set piece info",
    MSR_View_Piece_Data: "view piece data",
    MM_Calib: "calibration",
    other: "not understood",
  };
  const QC = { 1: "full", 2: "partial" };

  const S = {
    snap: null, // the last snapshot (server, cell, commands, fault_kinds)
    state: null,
    faults: [],
    counters: { by_command: {}, total: 0 },
    latency: {},
    log: [],
    connections: 0,
    skipped: 0,
    view: null, // the record shown in the part data view
    viewSource: null,
    results: null, // search results, or null for the recent list
    tab: "cell",
    token: null,
    snapshots: 0,
    updates: 0,
  };
  const dirty = new Set();
  let scheduled = false;

  // -- helpers ------------------------------------------------------------------------

  const $ = (id) => document.getElementById(id);

  function h(tag, props, ...children) {
    const el = document.createElement(tag);
    for (const [key, value] of Object.entries(props || {})) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "class") el.className = value;
      else if (key === "text") el.textContent = value;
      else if (key === "data") Object.assign(el.dataset, value);
      else if (key.startsWith("on")) el.addEventListener(key.slice(2), value);
      else el.setAttribute(key, value === true ? "" : value);
    }
    for (const child of children.flat()) {
      if (child === null || child === undefined || child === false) continue;
      el.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return el;
  }

  function clock(t, withMs = true) {
    if (t === null || t === undefined) return "–";
    const d = new Date(t * 1000);
    const two = (n) => String(n).padStart(2, "0");
    const base = `${two(d.getHours())}:${two(d.getMinutes())}:${two(d.getSeconds())}`;
    return withMs ? `${base}.${String(d.getMilliseconds()).padStart(3, "0")}` : base;
  }

  function duration(seconds) {
    const s = Math.max(0, Math.floor(seconds));
    const two = (n) => String(n).padStart(2, "0");
    return `${two(Math.floor(s / 3600))}:${two(Math.floor((s % 3600) / 60))}:${two(s % 60)}`;
  }

  function fixed(value, digits = 3) {
    return typeof value === "number" ? value.toFixed(digits) : "–";
  }

  function signed(value, digits = 3) {
    if (typeof value !== "number") return "–";
    const text = value.toFixed(digits);
    return value >= 0 ? `+${text}` : text;
  }

  function codeOf(routine) {
    const made = (S.snap?.commands || []).find((c) => c.routine === routine);
    return made ? made.code : "";
  }

  function judgeBadge(judge, big = false) {
    const size = big ? " big" : "";
    if (judge === 1) return h("span", { class: `badge ok${size}`, text: "OK" });
    if (judge === 0) return h("span", { class: `badge ng${size}`, text: "NG" });
    return h("span", { class: `badge warn${size}`, text: "aborted" });
  }

  // The three tolerance bands of one item: OK or NG each (beyond = bands exceeded).
  function tolBadges(beyond, tolerances, measured = true) {
    return h("span", { class: "tol" },
      [1, 2, 3].map((n) => {
        const tol = `tol${n} ±${tolerances[n - 1]}`;
        if (!measured) return h("span", { class: "na", title: `${tol}: not measured yet`, text: `T${n}` });
        const ng = beyond >= n;
        return h("span", { class: ng ? "ng" : "ok", title: ng ? `beyond ${tol}: NG` : `within ${tol}: OK`, text: `T${n}` });
      }));
  }

  function mark(...parts) {
    for (const part of parts) dirty.add(part);
    if (scheduled) return;
    scheduled = true;
    // A hidden tab gets no animation frames: draw on a timer then.
    const run = () => { scheduled = false; render(); };
    if (document.hidden) setTimeout(run, 50);
    else requestAnimationFrame(run);
  }

  function notice(text, kind = "warn", ms = 4000) {
    const el = $("notice");
    el.textContent = text;
    el.className = `notice ${kind}`;
    el.hidden = false;
    clearTimeout(notice.timer);
    notice.timer = setTimeout(() => { el.hidden = true; }, ms);
  }

  function setStatus(state, label) {
    const el = $("conn-status");
    el.dataset.state = state;
    el.querySelector(".label").textContent = label;
  }

  // -- the event stream -------------------------------------------------------------

  function connect() {
    const source = new EventSource("/events");
    source.addEventListener("snapshot", (ev) => applySnapshot(JSON.parse(ev.data)));
    source.addEventListener("update", (ev) => applyUpdate(JSON.parse(ev.data)));
    source.addEventListener("behind", (ev) => {
      const info = JSON.parse(ev.data);
      setStatus("behind", "Resynchronising");
      notice(`This page fell behind (${info.dropped} update(s) dropped); it was resynchronised.`);
    });
    source.addEventListener("control", (ev) => {
      const info = JSON.parse(ev.data);
      notice(`Control from ${info.peer}: ${info.what}`, "info", 3000);
    });
    source.onopen = () => setStatus("live", "Live");
    source.onerror = () => setStatus("offline", "Reconnecting…");
  }

  function applySnapshot(snap) {
    S.snap = snap;
    S.state = snap.state;
    S.faults = snap.faults;
    S.counters = snap.counters;
    S.latency = snap.latency;
    S.log = snap.log;
    S.connections = snap.connections;
    S.skipped = 0;
    S.snapshots += 1;
    if (!S.view && snap.state.main_view) {
      S.view = snap.state.main_view;
      S.viewSource = { kind: "main" };
    }
    setStatus("live", "Live");
    buildStatic();
    mark("header", "cell", "data", "faults", "counters", "chart", "log:all", "projects");
  }

  function applyUpdate(up) {
    S.updates += 1;
    if (up.state) { S.state = up.state; mark("cell", "data", "projects", "header"); }
    if (up.faults) { S.faults = up.faults; mark("faults"); }
    if (up.counters) { S.counters = up.counters; mark("counters", "header"); }
    if (up.connections !== undefined) { S.connections = up.connections; mark("header"); }
    if (up.latency) {
      for (const [routine, samples] of Object.entries(up.latency)) {
        const kept = (S.latency[routine] || []).concat(samples);
        S.latency[routine] = kept.slice(-SAMPLES);
      }
      mark("chart");
    }
    if (up.log) {
      S.log = S.log.concat(up.log).slice(-LOG_LIMIT);
      if (up.skipped) S.skipped += up.skipped;
      S.pendingLog = (S.pendingLog || []).concat(up.log);
      mark("log");
    }
    if (up.view) {
      // As Mech-Metrics does: 805 switches the main interface to the part's data.
      S.view = up.view.record;
      S.viewSource = { kind: "805", conn: up.view.conn, at: up.view.at };
      S.results = null;
      S.tab = "data";
      mark("data", "tabs");
    }
  }

  // -- control ------------------------------------------------------------------------

  async function control(method, path, body) {
    const headers = {};
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (S.token) headers[TOKEN_HEADER] = S.token;
    const msg = $("control-msg");
    try {
      const response = await fetch(path, {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body),
      });
      const data = await response.json().catch(() => ({}));
      if (!response.ok) {
        msg.className = "control-msg error";
        msg.textContent = data.error || `${response.status} ${response.statusText}`;
        if (response.status === 401) showTokenRow(true);
        return null;
      }
      msg.className = "control-msg ok";
      msg.textContent = okText(path, data);
      return data;
    } catch (err) {
      msg.className = "control-msg error";
      msg.textContent = `request failed: ${err}`;
      return null;
    }
  }

  function okText(path, data) {
    if (path === "/api/faults" && data.armed) return `armed: ${data.armed}`;
    if (data.removed) return `removed: ${data.removed}`;
    if (path === "/api/project") return `project ${data.active_project} is active`;
    if (path === "/api/tasks/abort") return `${data.aborted.length} open task(s) aborted`;
    if (path === "/api/reset") return "emulator reset";
    return "done";
  }

  function showTokenRow(show) {
    $("token-row").hidden = !show;
    $("control-lock").hidden = !show;
  }

  function readToken() {
    const url = new URL(window.location.href);
    const given = url.searchParams.get("token");
    if (given) {
      sessionStorage.setItem("mmkuka-token", given);
      url.searchParams.delete("token");
      history.replaceState(null, "", url.pathname + url.search + url.hash);
    }
    S.token = sessionStorage.getItem("mmkuka-token");
  }

  function faultBody() {
    const body = { fault: $("f-kind").value };
    const command = $("f-command").value;
    if (command) body.command = command;
    for (const [id, key] of [["f-part", "part"], ["f-count", "count"], ["f-after", "after"]]) {
      const text = $(id).value.trim();
      if (text !== "") body[key] = Number(text);
    }
    const process = $("f-process").value;
    if (process) body.process = process === "true";
    for (const input of $("f-options").querySelectorAll("input")) {
      const text = input.value.trim();
      if (text === "") continue;
      body[input.name] = input.dataset.kind === "text" ? input.value : Number(text);
    }
    return body;
  }

  const OPTION_INPUT = {
    seconds: { type: "number", step: "0.1", min: "0", placeholder: "1.0", label: "Seconds" },
    pause: { type: "number", step: "0.01", min: "0", placeholder: "0.02", label: "Pause (s)" },
    chunk: { type: "number", min: "1", placeholder: "1", label: "Chunk (bytes)" },
    size: { type: "number", min: "0", placeholder: "default", label: "Size (bytes)" },
    status: { type: "number", placeholder: "8007", label: "Status" },
    data: { type: "text", placeholder: "bytes sent as is", label: "Data", text: true },
    echo: { type: "text", placeholder: "code + 1", label: "Echo", text: true },
  };

  function buildOptions() {
    const kinds = S.snap?.fault_kinds || {};
    const box = $("f-options");
    box.replaceChildren();
    for (const name of kinds[$("f-kind").value] || []) {
      const spec = OPTION_INPUT[name] || { type: "text", label: name };
      box.append(h("label", {}, spec.label,
        h("input", { name, id: `f-opt-${name}`, type: spec.type, step: spec.step, min: spec.min, placeholder: spec.placeholder, data: { kind: spec.text ? "text" : "number" } })));
    }
  }

  function buildStatic() {
    // Parts of the form that depend on the snapshot: kinds, commands, parts.
    const kind = $("f-kind");
    const chosen = kind.value || "status";
    kind.replaceChildren(...Object.keys(S.snap.fault_kinds).map((k) => h("option", { value: k, text: k.replace("_", " ") })));
    kind.value = chosen in S.snap.fault_kinds ? chosen : Object.keys(S.snap.fault_kinds)[0];
    const command = $("f-command");
    const pick = command.value;
    command.replaceChildren(h("option", { value: "", text: "any command" }),
      ...S.snap.commands.map((c) => h("option", { value: c.routine, text: `${c.code} ${c.routine}` })));
    command.value = pick;
    const part = $("search-part");
    const partPick = part.value;
    part.replaceChildren(h("option", { value: "", text: "any" }),
      ...S.snap.cell.parts.map((p) => h("option", { value: p.part_id, text: String(p.part_id) })));
    part.value = partPick;
    buildOptions();
    showTokenRow(S.snap.server.token_required && !S.token);
  }

  function wire() {
    for (const tab of document.querySelectorAll(".tab")) {
      tab.addEventListener("click", () => { S.tab = tab.dataset.tab; mark("tabs"); });
    }
    $("f-kind").addEventListener("change", buildOptions);
    $("fault-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      control("POST", "/api/faults", faultBody());
    });
    $("f-clear").addEventListener("click", () => control("DELETE", "/api/faults"));
    $("abort-tasks").addEventListener("click", () => control("POST", "/api/tasks/abort", {}));
    const reset = $("reset");
    reset.addEventListener("click", () => {
      // Two clicks: the first arms the button for three seconds.
      if (!reset.classList.contains("armed")) {
        reset.classList.add("armed");
        reset.textContent = "Click again to reset";
        setTimeout(() => { reset.classList.remove("armed"); reset.textContent = "Reset emulator"; }, 3000);
        return;
      }
      reset.classList.remove("armed");
      reset.textContent = "Reset emulator";
      S.view = null;
      S.viewSource = null;
      control("POST", "/api/reset", {});
    });
    $("token-save").addEventListener("click", () => {
      S.token = $("token-input").value.trim() || null;
      if (S.token) sessionStorage.setItem("mmkuka-token", S.token);
      showTokenRow(false);
    });
    $("search").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const params = new URLSearchParams({ sn: $("search-sn").value.trim() });
      if ($("search-part").value) params.set("part", $("search-part").value);
      const response = await fetch(`/api/parts?${params}`);
      const data = await response.json();
      if (!response.ok) {
        $("search-info").textContent = data.error;
        return;
      }
      S.results = data.parts;
      $("search-info").textContent = `${data.parts.length} part(s) found`;
      if (data.parts.length) { S.view = data.parts[0]; S.viewSource = { kind: "search" }; }
      mark("data");
    });
    $("log-errors").addEventListener("change", () => mark("log:all"));
    $("log-pause").addEventListener("change", () => { if (!$("log-pause").checked) mark("log:all"); });
    window.addEventListener("resize", () => mark("chart"));
    setInterval(() => mark("header"), 1000);
  }

  // -- rendering ---------------------------------------------------------------------

  function render() {
    if (!S.snap) return;
    const all = new Set(dirty);
    dirty.clear();
    if (all.has("tabs") || all.has("data")) renderTabs();
    if (all.has("header")) renderHeader();
    if (all.has("projects")) renderProjects();
    if (all.has("cell")) renderCell();
    if (all.has("data")) renderData();
    if (all.has("faults")) renderFaults();
    if (all.has("counters")) renderCounters();
    if (all.has("chart")) renderChart();
    if (all.has("log:all")) renderLog(true);
    else if (all.has("log")) renderLog(false);
    // What has been drawn so far (tests and curious users read these).
    document.body.dataset.snapshots = String(S.snapshots);
    document.body.dataset.updates = String(S.updates);
  }

  function renderTabs() {
    for (const tab of document.querySelectorAll(".tab")) {
      tab.setAttribute("aria-selected", String(tab.dataset.tab === S.tab));
    }
    $("view-cell").hidden = S.tab !== "cell";
    $("view-data").hidden = S.tab !== "data";
    $("main").dataset.view = S.tab;
    $("tab-hint").textContent = S.tab === "cell" && S.view ? `part data: ${S.view.sn || "(no SN)"}` : "";
  }

  function renderHeader() {
    const snap = S.snap;
    $("fact-cell").textContent = snap.cell.name;
    $("fact-tcp").textContent = snap.server.tcp;
    const active = S.state.active_project;
    $("fact-project").textContent = active === null ? "none" : String(active);
    $("fact-conns").textContent = String(S.connections);
    $("fact-total").textContent = String(S.counters.total);
    $("fact-up").textContent = duration(Date.now() / 1000 - snap.server.started_at);
  }

  function renderProjects() {
    const active = S.state.active_project;
    $("projects").replaceChildren(...S.snap.cell.projects.map((p) => h("button", {
      type: "button", class: "btn project", "aria-pressed": String(p === active), data: { project: p },
      title: p === active ? "the active project" : "switch (as an 800 does: open tasks are aborted)",
      text: `Job ${p}`,
      onclick: () => { if (p !== active) control("POST", "/api/project", { project: p }); },
    })));
  }

  function itemRows(part, task) {
    // Every configured item, with the value the open task measured (if any).
    const measured = new Map();
    for (const item of task ? task.items : []) measured.set(`${item.feature}/${item.name}`, item);
    const rows = [];
    for (const feature of part.features) {
      feature.items.forEach((item, n) => {
        const got = measured.get(`${feature.index}/${item.name}`);
        rows.push(h("tr", { class: `${n === 0 ? "feature-first" : ""} ${got ? "" : "pending"}` },
          h("td", { class: "num", text: n === 0 ? String(feature.index) : "" }),
          h("td", { text: n === 0 ? feature.name + (feature.status ? ` (answers ${feature.status})` : "") : "" }),
          h("td", { text: item.name }),
          h("td", { class: "num mono", text: fixed(item.nominal) }),
          h("td", { class: "num mono", text: got ? fixed(got.value) : "–" }),
          h("td", { class: "num mono", text: got ? signed(got.deviation) : "–" }),
          h("td", {}, tolBadges(got ? got.beyond : 0, item.tolerances, Boolean(got)))));
      });
    }
    return rows;
  }

  function renderCell() {
    const state = S.state;
    const cards = S.snap.cell.parts.map((part) => {
      const task = state.open_tasks[String(part.part_id)];
      const last = state.last_results[String(part.part_id)];
      const inProject = state.active_project !== null && (!part.projects || part.projects.includes(state.active_project));
      const head = h("div", { class: "part-head" },
        h("span", { class: "part-title", text: `Part ${part.part_id}` }),
        part.name ? h("span", { class: "badge", text: `name ${part.name}` }) : null,
        part.rounds > 1 ? h("span", { class: "badge", text: `${part.rounds} rounds` }) : null,
        !inProject ? h("span", { class: "badge warn", text: "not in the active project" }) : null,
        h("span", { class: "spacer" }),
        task ? h("span", { class: "badge info", text: `task #${task.number} open` }) : h("span", { class: "badge", text: "idle" }));
      const taskLine = task ? h("div", { class: "task-line", id: `task-${part.part_id}` },
        h("span", {}, "Name ", h("b", { text: task.name })),
        h("span", {}, "SN ", h("b", { class: "task-sn", text: task.sn || "(not set)" })),
        h("span", {}, "Qc_Mode ", h("b", { text: `${task.qc_mode} ${QC[task.qc_mode] || ""}` })),
        h("span", {}, "Continuous_Mode ", h("b", { text: String(task.continuous_mode) })),
        h("span", {}, "Round ", h("b", { text: `${task.round}/${part.rounds}` })),
        h("span", {}, "Customs ", h("b", { text: task.customs.join(", ") })),
        h("span", {}, "Features ", h("b", { class: "task-features", text: `${task.features.length}/${part.features.length}` })))
        : null;
      const table = h("table", { class: "items" },
        h("thead", {}, h("tr", {}, ["#", "Feature", "Item", "Nominal", "Value", "Dev", "Tolerance bands"].map((t) => h("th", { text: t })))),
        h("tbody", {}, itemRows(part, task)));
      const result = last ? h("div", { class: "result-line", id: `last-${part.part_id}` },
        "Last result", judgeBadge(last.judge),
        h("span", {}, "Failed_Count ", h("b", { text: last.failed_count.join("/") })),
        h("span", {}, "SN ", h("b", { text: last.sn || "–" })),
        h("span", {}, `#${last.number} · ${clock(last.closed_at, false)}`))
        : h("div", { class: "result-line", text: "No result yet" });
      return h("article", { class: `part ${task ? "open" : ""} ${inProject ? "" : "other-project"}`, id: `part-${part.part_id}`, data: { part: part.part_id } },
        head, taskLine, table, result);
    });
    $("parts").replaceChildren(...cards);
    renderRecent();
  }

  function renderRecent() {
    // The last closed tasks, newest first: a quick look at the judgements.
    const rows = (S.state.recent || []).map((r) => h("tr", { class: r.aborted ? "aborted" : "", onclick: r.aborted ? null : () => { S.tab = "data"; showNumber(r); mark("tabs"); } },
      h("td", { class: "num", text: `#${r.number}` }),
      h("td", { class: "mono", text: r.sn || "–" }),
      h("td", { text: `part ${r.part_id} · ${r.name}` }),
      h("td", {}, judgeBadge(r.judge)),
      h("td", { class: "num mono", text: r.aborted ? r.abort_reason : r.failed_count.join(" / ") }),
      h("td", { class: "num", text: clock(r.closed_at, false) })));
    $("recent").replaceChildren(...(rows.length ? rows : [h("tr", {}, h("td", { class: "muted", colspan: "6", text: "No task closed yet." }))]));
  }

  function devBar(item) {
    // The deviation against the widest tolerance: green band = tol1, mark = deviation.
    const [t1, , t3] = item.tolerances;
    const scale = 50 / (t3 * 1.25);
    const left = Math.max(0, Math.min(100, 50 + item.deviation * scale));
    const band = h("span", { class: "band" });
    band.style.left = `${50 - t1 * scale}%`;
    band.style.width = `${2 * t1 * scale}%`;
    const markEl = h("span", { class: `mark ${item.beyond ? "ng" : ""}` });
    markEl.style.left = `${left}%`;
    return h("span", { class: "devbar", title: `deviation ${signed(item.deviation)} (tol1 ±${t1})` }, band, h("span", { class: "mid" }), markEl);
  }

  function renderData() {
    const list = S.results || (S.state.recent || []).filter((r) => !r.aborted);
    $("results-title").textContent = S.results ? "Search results" : "Recent parts";
    $("results").replaceChildren(...list.map((r) => h("li", {
      class: S.view && S.view.number === r.number ? "current" : "",
      onclick: () => showNumber(r),
    }, h("span", { class: "sn", text: r.sn || "(no SN)" }), h("span", { class: "muted", text: `part ${r.part_id}` }), judgeBadge(r.judge))));
    const box = $("data-record");
    const rec = S.view;
    if (!rec) return;
    box.dataset.sn = rec.sn;
    box.dataset.number = String(rec.number);
    const src = S.viewSource || {};
    const source = src.kind === "805"
      ? `Shown by MSR_View_Piece_Data (805) from connection #${src.conn} at ${clock(src.at)}`
      : src.kind === "main" ? "The part last shown by 805" : "Found by search";
    const facts = [
      ["Part ID", rec.part_id], ["Piece_Name", rec.name], ["Project", rec.project], ["Task", `#${rec.number}`],
      ["Qc_Mode", `${rec.qc_mode} ${QC[rec.qc_mode] || ""}`], ["Round", `${rec.round}/${rec.rounds}`],
      ["Continuous_Mode", rec.continuous_mode], ["Failed_Count 1/2/3", rec.failed_count.join(" / ")],
      ["Opened", clock(rec.opened_at)], ["Closed", clock(rec.closed_at)],
      ["Duration", `${((rec.closed_at - rec.opened_at) * 1000).toFixed(0)} ms`], ["Customs", rec.customs.join(", ")],
    ];
    const part = S.snap.cell.parts.find((p) => p.part_id === rec.part_id);
    const featureName = (index) => ((part && part.features.find((f) => f.index === index)) || {}).name || "";
    const rows = rec.items.map((item, n) => h("tr", { class: n && rec.items[n - 1].feature === item.feature ? "" : "feature-first" },
      h("td", { class: "num", text: n && rec.items[n - 1].feature === item.feature ? "" : String(item.feature) }),
      h("td", { text: n && rec.items[n - 1].feature === item.feature ? "" : featureName(item.feature) }),
      h("td", { text: item.name }),
      h("td", { class: "num mono", text: fixed(item.nominal) }),
      h("td", { class: "num mono", text: fixed(item.value) }),
      h("td", { class: "num mono", text: signed(item.deviation) }),
      h("td", { class: "mono muted", text: item.tolerances.map((t) => fixed(t, 2)).join(" / ") }),
      h("td", {}, devBar(item)),
      h("td", {}, tolBadges(item.beyond, item.tolerances))));
    box.replaceChildren(
      h("div", { class: "record-source", text: source }),
      h("div", { class: "record-head" }, h("span", { class: "record-sn", id: "record-sn", text: rec.sn || "(no SN)" }), judgeBadge(rec.judge, true),
        rec.aborted ? h("span", { class: "badge warn", text: rec.abort_reason }) : null),
      h("dl", { class: "kv" }, facts.map(([k, v]) => h("div", {}, h("dt", { text: k }), h("dd", { text: String(v) })))),
      rows.length ? h("table", { class: "items" },
        h("thead", {}, h("tr", {}, ["#", "Feature", "Item", "Nominal", "Value", "Deviation", "Tol 1/2/3", "Deviation vs tol 1", "Bands"].map((t) => h("th", { text: t })))),
        h("tbody", {}, rows)) : h("p", { class: "empty", text: "No feature was measured in this task." }));
  }

  async function showNumber(summary) {
    // The lists hold summaries: fetch the full record by its SN.
    const params = new URLSearchParams({ sn: summary.sn, part: String(summary.part_id), limit: "500" });
    const response = await fetch(`/api/parts?${params}`);
    if (!response.ok) return;
    const data = await response.json();
    const found = data.parts.find((r) => r.number === summary.number) || data.parts[0];
    if (found) { S.view = found; S.viewSource = { kind: "search" }; mark("data"); }
  }

  function renderFaults() {
    const items = S.faults.map((f) => {
      const what = f.command ? `${f.code} ${f.command}` : "any command";
      const opts = Object.entries(f.options).map(([k, v]) => `${k}=${v}`).join(" ");
      const times = f.count === null ? `always (fired ${f.fired})` : `${f.fired} of ${f.count} fired`;
      return h("li", { data: { index: f.index } },
        h("span", { class: "what" }, h("b", { text: f.fault }), ` ${opts} on ${what}`, f.part ? ` of part ${f.part}` : "", f.after ? `, after ${f.after}` : "", h("span", { class: "muted", text: ` · ${times}` })),
        h("button", { type: "button", title: "remove this fault", text: "×", onclick: () => control("DELETE", `/api/faults/${f.index}`) }));
    });
    $("faults").replaceChildren(...(items.length ? items : [h("li", { class: "none", text: "No fault armed: the emulator answers as Mech-Metrics would." })]));
  }

  function renderCounters() {
    const by = S.counters.by_command;
    const rows = [];
    const routines = S.snap.commands.map((c) => c.routine).concat(by.other ? ["other"] : []);
    for (const routine of routines) {
      const counts = by[routine] || {};
      const success = (S.snap.commands.find((c) => c.routine === routine) || {}).success;
      let total = 0;
      let ok = 0;
      const chips = [];
      for (const [label, n] of Object.entries(counts).sort()) {
        total += n;
        if (String(success) === label) ok += n;
        else chips.push(h("span", { class: "badge ng", title: label, text: `${label} × ${n}` }));
      }
      rows.push(h("tr", { class: total ? "" : "empty", data: { routine } },
        h("td", { class: "cmd" }, h("span", { class: "code", text: routine === "other" ? "???" : String(codeOf(routine)) }), SHORT[routine] || routine),
        h("td", { class: "num calls", text: String(total) }),
        h("td", { class: "num", text: String(ok) }),
        h("td", {}, h("span", { class: "chips" }, chips))));
    }
    $("counters").replaceChildren(...rows);
  }

  function quantile(sorted, q) {
    if (!sorted.length) return NaN;
    return sorted[Math.min(sorted.length - 1, Math.max(0, Math.ceil(q * sorted.length) - 1))];
  }

  function ms(value) {
    if (value >= 100) return value.toFixed(0);
    if (value >= 10) return value.toFixed(1);
    return value.toFixed(2);
  }

  function renderChart() {
    // One strip per command on a shared logarithmic axis: every recent call is a dot
    // at its service time; the bar marks p50, the tick p99.
    const canvas = $("latency");
    const routines = S.snap.commands.map((c) => c.routine);
    const ratio = window.devicePixelRatio || 1;
    const width = canvas.clientWidth || 400;
    const strip = 24;
    const axis = 20;
    const height = routines.length * strip + axis;
    canvas.style.height = `${height}px`;
    canvas.width = Math.round(width * ratio);
    canvas.height = Math.round(height * ratio);
    const g = canvas.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, width, height);
    const left = 122;
    const right = 92;
    const plot = Math.max(60, width - left - right);
    const all = routines.flatMap((r) => (S.latency[r] || []).map((s) => s[1]));
    const lo = Math.pow(10, Math.floor(Math.log10(Math.max(0.001, Math.min(...all, 0.1)))));
    const hi = Math.pow(10, Math.ceil(Math.log10(Math.max(...all, 1))));
    const span = Math.log10(hi) - Math.log10(lo);
    const x = (v) => left + ((Math.log10(Math.max(v, lo)) - Math.log10(lo)) / span) * plot;
    // decade grid
    g.strokeStyle = "#e3e7ec";
    g.fillStyle = "#66717f";
    g.font = "10px system-ui, sans-serif";
    g.textAlign = "center";
    g.textBaseline = "top";
    for (let d = lo; d <= hi * 1.001; d *= 10) {
      g.beginPath();
      g.moveTo(Math.round(x(d)) + 0.5, 0);
      g.lineTo(Math.round(x(d)) + 0.5, routines.length * strip);
      g.stroke();
      g.fillText(d >= 1 ? `${d} ms` : `${d}`, x(d), routines.length * strip + 5);
    }
    g.textAlign = "left";
    g.textBaseline = "middle";
    routines.forEach((routine, row) => {
      const top = row * strip;
      const mid = top + strip / 2;
      const samples = (S.latency[routine] || []).map((s) => s[1]);
      g.fillStyle = "#1c2430";
      g.font = "600 11px ui-monospace, monospace";
      g.fillText(String(codeOf(routine)), 4, mid);
      g.font = "11px system-ui, sans-serif";
      g.fillStyle = "#66717f";
      g.fillText(SHORT[routine] || routine, 34, mid);
      g.strokeStyle = "#eef1f4";
      g.beginPath();
      g.moveTo(left, top + strip - 0.5);
      g.lineTo(left + plot, top + strip - 0.5);
      g.stroke();
      if (!samples.length) {
        g.fillStyle = "#a3acb8";
        g.fillText("no calls yet", left + plot + 10, mid);
        return;
      }
      const sorted = samples.slice().sort((a, b) => a - b);
      const p50 = quantile(sorted, 0.5);
      const p99 = quantile(sorted, 0.99);
      g.fillStyle = "rgba(31, 78, 140, 0.35)";
      samples.forEach((v, i) => {
        const jitter = ((i * 7) % 9) - 4; // spread equal values a little, same each draw
        g.beginPath();
        g.arc(x(v), mid + jitter, 2.6, 0, 2 * Math.PI);
        g.fill();
      });
      g.fillStyle = "#1f4e8c";
      g.fillRect(x(p50) - 1.5, top + 3, 3, strip - 6);
      g.fillStyle = "#c62828";
      g.fillRect(x(p99) - 1, top + 6, 2, strip - 12);
      g.fillStyle = "#1c2430";
      g.font = "600 11px system-ui, sans-serif";
      g.fillText(`${ms(p50)}`, left + plot + 10, mid);
      g.font = "11px system-ui, sans-serif";
      g.fillStyle = "#66717f";
      g.fillText(`p99 ${ms(p99)}`, left + plot + 44, mid);
    });
  }

  function logRows(entry) {
    const err = !entry.ok;
    const who = `#${entry.conn}`;
    const fault = entry.fault ? ` [fault ${entry.fault}]` : "";
    const req = h("tr", { class: `req ${entry.request_ok ? "" : "error"}`, data: { seq: entry.seq }, title: entry.peer },
      h("td", { text: clock(entry.t) }), h("td", { text: who }), h("td", { class: "dir", text: "→" }),
      h("td", { class: "raw", text: entry.request }), h("td", { class: "meaning", text: entry.request_text }), h("td", { text: "" }));
    const rep = h("tr", { class: `rep ${err ? "error" : ""}`, data: { seq: entry.seq, status: entry.status ?? "" } },
      h("td", { text: clock(entry.t_reply) }), h("td", { text: who }), h("td", { class: "dir", text: "←" }),
      h("td", { class: "raw", text: entry.reply ?? "—" }), h("td", { class: "meaning", text: entry.reply_text + fault }),
      h("td", { class: "num", text: entry.ms === null ? "–" : entry.ms.toFixed(2) }));
    return [req, rep];
  }

  function renderLog(full) {
    if ($("log-pause").checked) return;
    const body = $("log-body");
    const errorsOnly = $("log-errors").checked;
    const keep = (e) => !errorsOnly || !e.ok || !e.request_ok;
    if (full) {
      const rows = [];
      for (let i = S.log.length - 1; i >= 0; i -= 1) if (keep(S.log[i])) rows.push(...logRows(S.log[i]));
      body.replaceChildren(...rows);
    } else {
      const fresh = (S.pendingLog || []).slice(-LOG_LIMIT).filter(keep);
      const rows = [];
      for (let i = fresh.length - 1; i >= 0; i -= 1) rows.push(...logRows(fresh[i]));
      body.prepend(...rows);
      while (body.children.length > 2 * LOG_LIMIT) body.lastElementChild.remove();
    }
    S.pendingLog = [];
    const info = `${S.log.length} newest exchange(s), newest first` + (S.skipped ? ` · ${S.skipped} scrolled past unseen` : "");
    $("log-info").textContent = info;
  }

  readToken();
  wire();
  connect();
})();
