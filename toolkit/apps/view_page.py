"""The HTML page of ``rcmkit view``: meshcat's viewer bundle inlined, the scene, the controls.

:func:`render` fills one template with the data of :func:`toolkit.apps.view.scene`: the page
creates a ``MeshCat.Viewer``, replays the scene's meshcat commands (base64 msgpack), clones
each template mesh for every arm that uses it (its own material: colour and opacity),
loads the animation clip paused, and drives it with its own controls: a time slider (one
step per display frame), play/pause, a speed menu (1x is real time: three.js' animation
mixer runs on the wall clock, scaled by ``timeScale``), two camera presets, and a panel with
the legend and each run's t, tracking error, RCM error and manipulability at the current
frame; each achieved tip path is drawn up to the current frame. Nothing is fetched: the
page works from ``file://`` with no network.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

_CSS = """
body { margin: 0; font: 13px/1.35 system-ui, sans-serif; }
#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#panel { position: absolute; top: 8px; left: 8px; background: rgba(255,255,255,.88);
  border-radius: 6px; padding: 8px 10px; max-width: 46vw; box-shadow: 0 1px 4px rgba(0,0,0,.25); }
#panel h1 { font-size: 14px; margin: 0 0 4px; }
#panel table { border-collapse: collapse; }
#panel td { padding: 1px 6px 1px 0; white-space: nowrap; font-variant-numeric: tabular-nums; }
.sw { display: inline-block; width: 12px; height: 12px; border-radius: 2px; vertical-align: -2px; }
#legend { margin-top: 4px; color: #333; }
#legend span { margin-right: 10px; white-space: nowrap; }
#bar { position: absolute; left: 8px; right: 8px; bottom: 8px; display: flex; gap: 8px;
  align-items: center; background: rgba(255,255,255,.88); border-radius: 6px; padding: 6px 10px; }
#slider { flex: 1; }
#play { min-width: 6.5em; }
#clock { font-variant-numeric: tabular-nums; min-width: 12em; }
"""

_BODY = """
<div id="meshcat-pane"></div>
<div id="panel"><h1 id="title"></h1><table id="runs"></table><div id="legend"></div>
<div id="geometry" style="color:#666;font-size:11px"></div></div>
<div id="bar">
  <button id="play" type="button" title="play / pause (space)">&#9654; play</button>
  <input id="slider" type="range" min="0" value="0" step="1" aria-label="time">
  <span id="clock"></span>
  <label>speed <select id="speed">
    <option value="0.1">0.1x</option><option value="0.25">0.25x</option>
    <option value="0.5">0.5x</option><option value="1" selected>1x (real time)</option>
    <option value="2">2x</option><option value="4">4x</option></select></label>
  <button id="cam_arm" type="button">whole arm</button>
  <button id="cam_trocar" type="button">trocar</button>
</div>
"""

_JS = r"""
(function () {
  const marks = [["start", performance.now()]];
  const D = JSON.parse(document.getElementById("rcmkit-data").textContent);
  const viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  window.rcmkitViewer = viewer;
  function bytes(s) {
    const b = atob(s), u = new Uint8Array(b.length);
    for (let i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
    return u;
  }
  const split = (p) => p.split("/").filter((x) => x.length);
  marks.push(["viewer", performance.now()]);
  for (const c of D.commands) viewer.handle_command_bytearray(bytes(c));
  marks.push(["commands", performance.now()]);
  for (const c of D.clones) {
    const src = viewer.scene_tree.find(split(c.src).concat(["<object>"])).object;
    const obj = src.clone();
    obj.material = src.material.clone();
    obj.material.color.setHex(c.colour);
    obj.material.opacity = c.opacity;
    obj.material.transparent = c.opacity < 1;
    obj.material.depthWrite = c.opacity >= 1;
    viewer.set_object(split(c.dst), obj);
  }
  marks.push(["clones", performance.now()]);
  viewer.handle_command_bytearray(bytes(D.animation));
  marks.push(["animation", performance.now()]);
  const A = viewer.animator;
  // Schedule every action (loaded paused) so that seeking applies its pose at once.
  for (const a of A.actions) a.play();
  const times = D.times, F = times.length, T = times[F - 1];
  const slider = document.getElementById("slider"), play = document.getElementById("play");
  const clock = document.getElementById("clock"), speed = document.getElementById("speed");
  slider.max = F - 1;
  document.getElementById("title").textContent = D.title;
  document.title = D.title;
  const rows = document.getElementById("runs");
  const cells = D.runs.map((r) => {
    const tr = rows.insertRow();
    tr.insertCell().innerHTML = '<span class="sw"></span> ';
    tr.cells[0].firstChild.style.background = r.colour;
    tr.cells[0].appendChild(document.createTextNode(r.label));
    return [tr.insertCell(), tr.insertCell(), tr.insertCell(), tr.insertCell()];
  });
  const legend = document.getElementById("legend");
  const items = [["#000000", "desired tip path"], ["#C00000", "trocar point"],
                 ["#E8B4A0", "incision"], ["#777777", "trocar sleeve"],
                 [D.runs[0].colour, "RCM error x" + D.rcm_gain + " (trocar to shaft)"]];
  if (D.runs.some((r) => r.ghost)) items.push(["#BBBBBB", "planned arm q_ref (ghost)"]);
  for (const [c, t] of items) {
    const s = document.createElement("span");
    s.innerHTML = '<span class="sw"></span> ';
    s.firstChild.style.background = c;
    s.appendChild(document.createTextNode(t));
    legend.appendChild(s);
  }
  document.getElementById("geometry").textContent = "links: " + D.geometry.join("; ");
  const paths = D.runs.map((r, k) => viewer.scene_tree.find(["runs", String(k), "path", "<object>"]).object);
  // A figure the run file does not have (NaN there, null here) shows as a dash.
  const fmt = (v, scale, digits) => (v === null ? "\u2013" : (v * scale).toFixed(digits));
  let frame = -1;
  function show(k) {
    k = Math.max(0, Math.min(F - 1, k));
    if (k === frame) return;
    frame = k;
    slider.value = k;
    clock.textContent = "t = " + times[k].toFixed(3) + " s / " + T.toFixed(3) + " s";
    D.runs.forEach((r, i) => {
      const c = cells[i];
      c[0].textContent = "t " + fmt(r.t[k], 1, 3) + " s";
      c[1].textContent = "tracking " + fmt(r.tracking_mm[k], 1, 3) + " mm";
      c[2].textContent = "RCM " + fmt(r.rcm_mm[k], 1e3, 2) + " \u00b5m";
      c[3].textContent = "\u03bc " + fmt(r.mu[k], 1, 4);
      paths[i].geometry.setDrawRange(0, k + 1);
    });
    viewer.set_dirty();
  }
  function seek(k) {
    const t = times[Math.max(0, Math.min(F - 1, k))];
    A.seek(t);
    A.display_progress(t);
    show(k);
  }
  function frameAt(t) {
    let lo = 0, hi = F - 1;
    while (lo < hi) { const m = (lo + hi + 1) >> 1; if (times[m] <= t + 1e-9) lo = m; else hi = m - 1; }
    return lo;
  }
  function toggle() {
    if (A.playing) { A.pause(); }
    else {
      if (frame >= F - 1) seek(0);
      A.mixer.timeScale = parseFloat(speed.value);
      A.play();
    }
  }
  play.addEventListener("click", toggle);
  document.addEventListener("keydown", (e) => {
    // A focused button already turns the space bar into its own click.
    if (e.code === "Space" && !["SELECT", "BUTTON"].includes(e.target.tagName)) {
      e.preventDefault();
      toggle();
    }
  });
  slider.addEventListener("input", () => { if (A.playing) A.pause(); seek(parseInt(slider.value, 10)); });
  speed.addEventListener("change", () => { A.mixer.timeScale = parseFloat(speed.value); });
  // Camera presets: meshcat's camera lives in a y-up frame rotated onto the world's z-up one.
  function look(target, dist) {
    const dir = [1.0, -1.3, 0.8], n = Math.hypot(...dir);
    const eye = target.map((v, i) => v + dist * dir[i] / n);
    viewer.camera.position.set(eye[0], eye[2], -eye[1]);
    viewer.controls.target.set(target[0], target[2], -target[1]);
    viewer.controls.update();
    viewer.set_dirty();
  }
  const lo = D.bbox[0], hi = D.bbox[1];
  const mid = lo.map((v, i) => (v + hi[i]) / 2);
  const size = Math.hypot(...hi.map((v, i) => v - lo[i]));
  const camArm = () => look(mid, 1.1 * size + 0.15), camTrocar = () => look(D.look_at, 0.25);
  document.getElementById("cam_arm").addEventListener("click", camArm);
  document.getElementById("cam_trocar").addEventListener("click", camTrocar);
  camArm();
  seek(0);
  let shownPlaying = false;
  function tick() {
    show(frameAt(A.time));  // meshcat's animator keeps A.time: playing, seeking, finished
    if (A.playing !== shownPlaying) {
      shownPlaying = A.playing;
      play.innerHTML = A.playing ? "&#10074;&#10074; pause" : "&#9654; play";
    }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);
  marks.push(["ready", performance.now()]);
  window.rcmkitView = { marks: marks, frames: F, seek: seek, toggle: toggle, frame: () => frame,
                        playing: () => A.playing, runs: D.runs.length };
})();
"""


def meshcat_bundle() -> str:
    """The text of meshcat's viewer bundle (three.js and the MeshCat viewer, UMD build)."""
    import meshcat

    return (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text("utf-8")


def render(data: dict[str, Any]) -> str:
    """The whole page: CSS, controls, meshcat's bundle, the scene data (JSON), the page script."""
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    title = str(data.get("title", "rcmkit view")).replace("&", "&amp;").replace("<", "&lt;")
    bundle = meshcat_bundle().replace("</script", "<\\/script")
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"generator\" content=\"rcmkit view (meshcat)\"><title>{title}</title>"
            f"<style>{_CSS}</style></head><body>{_BODY}"
            f"<script>{bundle}</script>\n"
            f"<script id=\"rcmkit-data\" type=\"application/json\">{payload}</script>\n"
            f"<script>{_JS}</script></body></html>\n")
