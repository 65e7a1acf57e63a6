// The match viewer: a client of the public API like any other. It reads the matchers, area
// methods, defaults and limits from GET /v1/info (and the area methods the OpenAPI schema
// offers), uploads each chosen file once with POST /v1/images, matches by id with
// POST /v1/match and draws the answer (draw.js). Every error is shown as the API words it.
// The API key, when the service needs one, is typed once and kept in sessionStorage.
"use strict";

(() => {
  const KEY = "a2pm.apiKey";
  const $ = (id) => document.getElementById(id);
  const state = {info: null, files: [null, null], urls: [null, null], uploads: new Map(),
                 pixels: new Map(), answer: null, images: [null, null]};

  // ------------------------------------------------------------------ the API

  class ApiError extends Error {
    constructor(status, code, message, field) {
      super(message);
      Object.assign(this, {status, code, field});
    }
  }

  async function api(method, path, form) {
    const headers = {};
    const key = sessionStorage.getItem(KEY);
    if (key) headers["X-API-Key"] = key;
    let res;
    try {
      res = await fetch(path, {method, headers, body: form});
    } catch (exc) {
      throw new ApiError(0, "no_answer", `the service did not answer: ${exc.message}`, null);
    }
    const text = await res.text();
    let body = null;
    try { body = JSON.parse(text); } catch (_) { /* not JSON: shown as text */ }
    if (!res.ok) {
      const e = body && body.error;
      if (e && typeof e.message === "string") {
        throw new ApiError(res.status, e.code, e.message, e.field);
      }
      throw new ApiError(res.status, "http_error",
                         `HTTP ${res.status} ${res.statusText}: ${text.slice(0, 300)}`, null);
    }
    return body;
  }

  function showError(err) {
    const box = $("error");
    if (!err) { box.hidden = true; return; }
    $("error-message").textContent = err.message;
    const parts = [];
    if (err.status) parts.push(`HTTP ${err.status}`);
    if (err.code) parts.push(err.code);
    if (err.field) parts.push(`field ${err.field}`);
    $("error-detail").textContent = parts.join(" \u00b7 ");
    box.hidden = false;
    if (err.status === 401) askKey(err.message);
  }

  function askKey(why) {
    $("key-panel").hidden = false;
    if (why) $("key-note").textContent = `${why}. The key is kept in this tab only (sessionStorage).`;
    $("api-key").focus();
  }

  // ------------------------------------------------------------------ the choices

  async function areaChoices(info) {
    const names = [...info.area_methods];
    try {  // the schema may offer more than /v1/info lists (e.g. "auto")
      const doc = await api("GET", "/openapi.json");
      const area = doc.components.schemas.MatchOptions.properties.area;
      for (const s of area.anyOf || [area]) {
        for (const v of s.enum || []) if (!names.includes(v)) names.push(v);
      }
    } catch (_) { /* the schema is optional here */ }
    return names;
  }

  function fill(select, values, chosen) {
    select.replaceChildren(...values.map((v) => new Option(v, v, false, v === chosen)));
  }

  // document.body.dataset.info: "loading", then "ready" once every choice is filled (or
  // "error"): what a script driving the page waits for before choosing
  async function loadInfo() {
    setStatus("reading /v1/info ...");
    document.body.dataset.info = "loading";
    try {
      const info = await api("GET", "/v1/info");
      state.info = info;
      fill($("matcher"), info.matchers, info.defaults.matcher);
      fill($("area"), await areaChoices(info), info.defaults.area);
      if (!$("size").value) $("size").value = info.defaults.size;
      $("size").title = `32 to ${info.limits.max_size} (this service's max_size)`;
      $("service").textContent = `a2pm ${info.versions.a2pm} \u00b7 ${info.engine} engine` +
        (info.auth ? " \u00b7 API key" : "");
      $("key-panel").hidden = !info.auth;
      if (info.auth) $("key-note").textContent = "Key accepted (kept in this tab only).";
      showError(null);
      setStatus("");
      document.body.dataset.info = "ready";
    } catch (err) {
      setStatus("");
      showError(err);
      document.body.dataset.info = "error";
    }
  }

  // ------------------------------------------------------------------ the images

  function setFile(side, file) {
    if (!file) return;
    if (state.urls[side]) URL.revokeObjectURL(state.urls[side]);
    state.files[side] = file;
    state.urls[side] = URL.createObjectURL(file);
    const thumb = $(`thumb${side}`);
    thumb.src = state.urls[side];
    thumb.hidden = false;
    thumb.alt = file.name;
    $(`drop${side}`).querySelector(".drop-text").textContent = file.name;
    $(`id${side}`).value = "";
  }

  function loadImage(url) {
    return new Promise((resolve) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => resolve(null);
      img.src = url;
    });
  }

  // the id of one side: the typed id, else the chosen file's (uploaded once)
  async function sideId(side) {
    const typed = $(`id${side}`).value.trim();
    if (typed) return typed;
    const file = state.files[side];
    if (!file) {
      throw new ApiError(0, null, `image ${side}: choose or drop a file, or give an uploaded id`,
                         `image${side}`);
    }
    if (state.uploads.has(file)) return state.uploads.get(file);
    setStatus("uploading (POST /v1/images) ...");
    const form = new FormData();
    form.append("image", file, file.name);
    const area = $("area").value;
    if (state.info && state.info.area_methods.includes(area)) form.append("area", area);
    const out = await api("POST", "/v1/images", form);
    state.uploads.set(file, out.id);
    state.pixels.set(out.id, state.urls[side]);
    const list = $("uploaded");
    if (![...list.options].some((o) => o.value === out.id)) {
      list.append(new Option(`${file.name} (${out.width} x ${out.height})`, out.id));
    }
    return out.id;
  }

  // ------------------------------------------------------------------ the options

  function number(text) {
    return /^-?\d+(\.\d+)?([eE][-+]?\d+)?$/.test(text) ? Number(text) : text;
  }

  // "fx,fy,cx,cy" or a 3x3 JSON matrix; anything else is sent as typed (the API words why not)
  function intrinsics(text) {
    if (text.startsWith("[")) {
      try { return JSON.parse(text); } catch (_) { return text; }
    }
    const v = text.split(",").map((t) => t.trim());
    if (v.length !== 4 || v.some((t) => typeof number(t) !== "number")) return text;
    const [fx, fy, cx, cy] = v.map(Number);
    return [[fx, 0, cx], [0, fy, cy], [0, 0, 1]];
  }

  function options() {
    const out = {matcher: $("matcher").value, area: $("area").value};
    const size = $("size").value.trim();
    if (size) out.size = number(size);
    for (const k of ["K0", "K1"]) {
      const t = $(k).value.trim();
      if (t) out[k] = intrinsics(t);
    }
    return out;
  }

  // ------------------------------------------------------------------ match and draw

  function setStatus(text) { $("status").textContent = text; }

  async function run(event) {
    event.preventDefault();
    const result = $("result");
    result.dataset.state = "busy";
    $("run").disabled = true;
    showError(null);
    try {
      const ids = await Promise.all([sideId(0), sideId(1)]);  // both at once: two workers
      const form = new FormData();
      form.append("image0_id", ids[0]);
      form.append("image1_id", ids[1]);
      form.append("options", JSON.stringify(options()));
      setStatus("matching (POST /v1/match) ...");
      const answer = await api("POST", "/v1/match", form);
      const urls = ids.map((id) => state.pixels.get(id) || null);
      state.images = await Promise.all(urls.map((u) => (u ? loadImage(u) : null)));
      state.answer = answer;
      const thin = $("thin");
      thin.max = String(answer.matches.count);
      thin.value = String(answer.matches.count);
      result.hidden = false;
      render();
      report(answer);
      setStatus(`done in ${answer.timings.total.toFixed(2)} s`);
      result.dataset.state = "done";
    } catch (err) {
      setStatus("");
      showError(err);
      result.dataset.state = "error";
    } finally {
      $("run").disabled = false;
    }
  }

  function render() {
    const a = state.answer;
    if (!a) return;
    const canvas = $("canvas");
    const width = Math.max(320, Math.min(1600, canvas.parentElement.clientWidth - 2));
    const view = {max: Number($("thin").value), inliers: $("show-inliers").checked,
                  outliers: $("show-outliers").checked, areas: $("show-areas").checked};
    const out = A2PMDraw.draw(canvas, a, state.images, width, view);
    const mask = A2PMDraw.inlierMask(a);
    const inliers = mask ? mask.filter(Boolean).length : null;
    Object.assign($("result").dataset, {
      matches: a.matches.count, drawn: out.drawn, inliers: inliers === null ? "" : inliers,
      areaBoxes: out.areaBoxes, screened: out.screened, scale: out.scale, dx: out.dx});
    $("thin-label").textContent = `${out.drawn} of ${a.matches.count} drawn`;
    $("counts").textContent = `${a.matches.count} matches \u00b7 ${out.drawn} drawn \u00b7 ` +
      (inliers === null ? "no inlier mask" : `${inliers} inliers`);
  }

  function row(dl, name, value) {
    if (value === undefined || value === null || value === "") return;
    const dt = document.createElement("dt");
    const dd = document.createElement("dd");
    dt.textContent = name;
    dd.textContent = value;
    dl.append(dt, dd);
  }

  // F's entries span orders of magnitude: small ones in exponent form
  function num(v) {
    return v === 0 || Math.abs(v) >= 1e-3 ? v.toFixed(4) : v.toExponential(3);
  }

  function matrix(m) {
    return m.map((r) => (Array.isArray(r) ? r : [r]).map(num).join("  ")).join("\n");
  }

  function report(a) {
    const areas = a.areas || [];
    const kept = areas.filter((r) => r.kept).length;
    const screened = (a.screened_out || []).length;
    $("areas-summary").textContent = (a.settings || {}).area !== "none"
      ? `${kept} kept / ${areas.length} point-matched / ${a.n_area_pairs} found` +
        (a.screened_out ? ` / ${screened} screened out (dashed gray)` : "") +
        (a.fallback_used ? " \u00b7 none kept: whole-image matches" : "")
      : "none (area method 'none')";
    $("legend-areas").replaceChildren(...areas.map((r, k) => {
      const li = document.createElement("li");
      const chip = document.createElement("i");
      chip.className = r.kept ? "chip" : "chip dotted";
      chip.style.borderColor = A2PMDraw.areaColour(k);
      chip.style.backgroundColor = r.kept ? A2PMDraw.areaColour(k) : "transparent";
      li.append(chip, ` ${k + 1}: ${r.status}, ${r.matches} matches, ${r.inliers} inliers` +
                (r.score === null || r.score === undefined ? "" : `, score ${r.score.toFixed(2)}`));
      return li;
    }));
    const pose = $("pose");
    pose.replaceChildren();
    row(pose, "model", a.pose.model);
    row(pose, "inliers", `${a.pose.n_inliers} of ${a.matches.count}`);
    if (a.pose.R) row(pose, "R", matrix(a.pose.R));
    if (a.pose.t) row(pose, "t", matrix(a.pose.t));
    if (a.pose.F) row(pose, "F", matrix(a.pose.F));
    if (!a.pose.R && !a.pose.F) row(pose, "pose", "none found");
    const s = $("settings");
    s.replaceChildren();
    const st = a.settings || {};
    row(s, "matcher", st.matcher);
    row(s, "area", st.area);
    row(s, "area_used", a.area_used ?? st.area_used);
    row(s, "auto_reason", a.auto_reason ?? st.auto_reason);
    row(s, "size", st.size);
    row(s, "images", `${a.image0.width} x ${a.image0.height} | ${a.image1.width} x ${a.image1.height}`);
    const hits = Object.entries(a.cache_hits || {}).filter(([, v]) => v).map(([k]) => k);
    row(s, "cached", hits.join(", ") || "nothing");
    const body = $("timings").tBodies[0];
    body.replaceChildren(...Object.entries(a.timings || {}).map(([k, v]) => {
      const tr = document.createElement("tr");
      const name = document.createElement("th");
      const value = document.createElement("td");
      name.textContent = k;
      value.textContent = v.toFixed(3);
      tr.append(name, value);
      return tr;
    }));
  }

  // ------------------------------------------------------------------ wiring

  function wire() {
    for (const side of [0, 1]) {
      $(`file${side}`).addEventListener("change", (e) => setFile(side, e.target.files[0]));
      const drop = $(`drop${side}`);
      drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
      drop.addEventListener("dragleave", () => drop.classList.remove("over"));
      drop.addEventListener("drop", (e) => {
        e.preventDefault();
        drop.classList.remove("over");
        const files = [...e.dataTransfer.files];
        setFile(side, files[0]);
        if (files.length > 1) setFile(1 - side, files[1]);
      });
    }
    $("match-form").addEventListener("submit", run);
    $("key-form").addEventListener("submit", (e) => {
      e.preventDefault();
      const key = $("api-key").value.trim();
      if (key) sessionStorage.setItem(KEY, key); else sessionStorage.removeItem(KEY);
      $("api-key").value = "";
      loadInfo();
    });
    $("key-forget").addEventListener("click", () => {
      sessionStorage.removeItem(KEY);
      loadInfo();
    });
    for (const id of ["thin", "show-inliers", "show-outliers", "show-areas"]) {
      $(id).addEventListener("input", render);
    }
    window.addEventListener("resize", render);
  }

  wire();
  loadInfo();
})();
