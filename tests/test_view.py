"""``rcmkit view``: the page's structure (frames, geometry, runs, size) and the page in a real browser."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import umsgpack

from toolkit.apps.animate import arm_points
from toolkit.apps.cli import main
from toolkit.apps.view import ArmGeometry, ViewError, build_page, run_label, write_page
from toolkit.apps.view_page import meshcat_bundle
from toolkit.core.runfile import save_series
from toolkit.model.kinematics import Kinematics
from toolkit.model.metrics import state_metrics
from toolkit.model.robot import panda
from toolkit.problem import load_problem


def _run(path: Path, n: int = 400, method: str = "synthetic", amp: float = 0.05,
         dynamic: bool = False, robot=None, q0=None) -> Path:
    """A synthetic run of ``n`` ms: q moves along a small joint-space sinusoid from q0."""
    p = load_problem("paper_sinusoid").with_(duration=n * 1e-3)
    robot = robot or p.robot
    q0 = p.q0 if q0 is None else np.asarray(q0, dtype=float)
    kin = Kinematics(robot)
    t = p.times()
    q = q0 + amp * np.sin(2 * np.pi * t[:, None] / t[-1]) * np.linspace(1, 0.3, robot.nq)
    tip = state_metrics(kin, q, np.zeros(3), np.zeros((len(q), 3)))["tip"]
    r_rcm = p.r_rcm if robot is p.robot else kin.evaluate(q[0])["shaft_start"] * 0.3 + tip[0] * 0.7
    series = {"t": t, "q": q, "qdot": np.diff(q, axis=0) / p.dt, "tip": tip,
              "tip_des": tip[0] + (tip - tip[0]) * 0.9, "rcm_point": r_rcm}
    meta = {"problem": p.meta(), "method": {"name": method}, "robot": robot.record(),
            "tool_length": robot.tool_length}
    if dynamic:
        series["q_ref"] = q + 0.02
        meta["regime"] = "dynamic"
    save_series(path, series, meta)
    return path


def _data(html: str) -> dict:
    m = re.search(r'<script id="rcmkit-data" type="application/json">(.*?)</script>', html, re.S)
    assert m, "the page has no scene data"
    return json.loads(m.group(1))


def _decode(s: str) -> dict:
    return umsgpack.unpackb(base64.b64decode(s))


def _f32(ext: umsgpack.Ext) -> np.ndarray:
    assert ext.type == 0x17  # Float32Array in meshcat's msgpack codec
    return np.frombuffer(ext.data, dtype=np.float32)


def _size_bound(data: dict, n_objects: int, mesh_bytes: int) -> int:
    """The stated bound: bundle + 1.4 x mesh bytes + 80 B per animated object per frame + 64 kB."""
    return len(meshcat_bundle()) + int(1.4 * mesh_bytes) + 80 * len(data["times"]) * n_objects + 65536


def test_page_structure_two_runs_and_a_ghost(tmp_path: Path):
    a = _run(tmp_path / "a.npz", method="vprnn")
    b = _run(tmp_path / "b.npz", method="proxqp-warm", amp=0.08, dynamic=True)
    html = build_page([a, b], fps=50)
    data = _data(html)
    assert "<script src=" not in html and "http://" not in html.split("<script>", 1)[0]
    assert [r["label"] for r in data["runs"]] == ["vprnn", "proxqp-warm (dynamic)"]
    assert run_label({"method": {"method": "daqp", "options": {}}, "regime": "dynamic"}) == "daqp (dynamic)"
    assert data["runs"][0]["colour"] != data["runs"][1]["colour"]
    assert [r["ghost"] for r in data["runs"]] == [False, True]
    F = len(data["times"])
    assert F == 21 and data["times"][-1] == pytest.approx(0.4)  # 0.4 s at 50 frames/s
    for r in data["runs"]:
        assert all(len(r[k]) == F for k in ("t", "tracking_mm", "rcm_mm", "mu"))
    paths = {_decode(c)["path"] for c in data["commands"]}
    robot = load_problem("paper_sinusoid").robot
    n_parts = len(ArmGeometry(robot).parts)
    assert n_parts == (robot.nq + 1) + robot.nq  # LWR4+: no meshes, cylinders and spheres
    assert {f"/robots/0/{i}" for i in range(n_parts)} <= paths  # sent once for both runs
    assert not any(p.startswith("/robots/1") for p in paths)
    for k in (0, 1):
        assert {f"/runs/{k}/{w}/shape" for w in ("tool", "tip", "goal", "rcm_bar")} <= paths
        assert f"/runs/{k}/path" in paths
    assert {"/desired/0", "/desired/1", "/trocar/0/sleeve", "/trocar/0/incision"} <= paths
    dst = [c["dst"] for c in data["clones"]]
    assert len(dst) == 3 * n_parts  # two arms and one ghost
    assert sum(d.startswith("/runs/1/ghost/") for d in dst) == n_parts
    anim = _decode(data["animation"])
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    assert set(dst) | {f"/runs/{k}/{w}" for k in (0, 1) for w in ("tool", "tip", "goal", "rcm_bar")} \
        | {"/runs/1/ghost_tool"} == set(clips)
    for clip in clips.values():
        for tr in clip["tracks"]:
            assert len(_f32(tr["times"])) == F
    # The animated values are the run's states at the display frames.
    d = np.load(b)
    idx = np.arange(F) * 20  # 50 frames/s of 1 kHz states
    tip = _f32(clips["/runs/1/tip"]["tracks"][0]["values"]).reshape(F, 3)
    np.testing.assert_allclose(tip, d["tip"][idx], atol=1e-6)
    joint3 = _f32(clips[f"/runs/1/ghost/{robot.nq + 1 + 2}"]["tracks"][0]["values"]).reshape(F, 3)
    np.testing.assert_allclose(joint3, [arm_points(robot, q)[0][3] for q in d["q_ref"][idx]], atol=1e-6)
    tool = {tr["name"]: _f32(tr["values"]).reshape(F, -1) for tr in clips["/runs/0/tool"]["tracks"]}
    np.testing.assert_allclose(tool[".scale"][:, 1], robot.tool_length, rtol=1e-6)
    plan = {tr["name"]: _f32(tr["values"]).reshape(F, -1) for tr in clips["/runs/1/ghost_tool"]["tracks"]}
    mid = [arm_points(robot, q)[1].mean(axis=0) for q in d["q_ref"][idx]]  # planned shaft's middle
    np.testing.assert_allclose(plan[".position"], mid, atol=1e-6)
    size = len(html.encode())
    bound = _size_bound(data, len(clips), 0)
    assert size <= bound, f"page of {size} B over the bound {bound} B"


def test_panda_links_are_its_urdf_meshes_placed_like_the_chain(tmp_path: Path):
    robot = panda(0.2)
    q0 = (robot.q_min + robot.q_max) / 2
    run = _run(tmp_path / "panda.npz", n=100, robot=robot, q0=q0)
    arm = ArmGeometry(robot, "collision")
    assert "collision geometry" in arm.source
    meshes = [p for p in arm.parts if p.kind == "mesh"]
    assert len(meshes) >= robot.nq and all(len(p.faces) for p in meshes)
    # A link-7 mesh moves with joint 7 of the robot's own (reduced) model.
    import pinocchio as pin

    q = q0 + 0.3
    red = robot.pin_model
    data = red.createData()
    pin.forwardKinematics(red, data, robot.pin_configuration(q))
    k = next(i for i, p in enumerate(arm.parts) if p.name.startswith("panda_link7"))
    T = arm.placements(q)[k]
    go = arm._geom.geometryObjects[arm._keep[k]]
    np.testing.assert_allclose(T, (data.oMi[robot.nq] * go.placement).homogeneous, atol=1e-9)
    html = build_page([run], fps=20, meshes="collision")
    page = _data(html)
    sent = [_decode(c) for c in page["commands"] if _decode(c)["path"].startswith("/robots/0/")]
    geoms = [g for s in sent for g in s["object"]["geometries"] if g["type"] == "BufferGeometry"]
    assert len(geoms) == len(meshes)
    mesh_bytes = sum(p.vertices.nbytes + p.faces.nbytes for p in meshes)
    clips = _decode(page["animation"])["animations"]
    assert len(html.encode()) <= _size_bound(page, len(clips), mesh_bytes)


@pytest.mark.slow
def test_panda_visual_meshes_page_within_the_bound(tmp_path: Path):
    robot = panda(0.2)
    run = _run(tmp_path / "panda.npz", n=200, robot=robot, q0=(robot.q_min + robot.q_max) / 2)
    arm = ArmGeometry(robot, "visual")
    assert "visual geometry" in arm.source and all(p.kind == "mesh" for p in arm.parts)
    html = build_page([run], fps=30, meshes="visual")
    page = _data(html)
    mesh_bytes = sum(p.vertices.nbytes + p.faces.nbytes for p in arm.parts)
    assert mesh_bytes > 1_000_000  # the real visual meshes, not the coarse collision ones
    clips = _decode(page["animation"])["animations"]
    assert len(html.encode()) <= _size_bound(page, len(clips), mesh_bytes)


def test_figures_a_run_lacks_are_dashes_and_a_broken_plan_no_ghost(tmp_path: Path):
    run = _run(tmp_path / "a.npz", n=100, dynamic=True)
    d = dict(np.load(run))
    meta = json.loads(str(d.pop("meta")))
    kin = Kinematics(load_problem("paper_sinusoid").robot)
    sm = state_metrics(kin, d["q"], d["rcm_point"], d["tip_des"])
    d.update({k: sm[k] for k in ("tracking_error", "rcm_error", "manipulability")})
    d["rcm_error"][50:] = np.nan  # e.g. ticks after a failure
    d["q_ref"][30] = np.nan
    save_series(tmp_path / "b.npz", d, meta)
    html = build_page([tmp_path / "b.npz"], fps=100)
    m = re.search(r'<script id="rcmkit-data" type="application/json">(.*?)</script>', html, re.S)
    data = json.loads(m.group(1), parse_constant=lambda c: pytest.fail(f"{c} in the page's JSON"))
    rcm = data["runs"][0]["rcm_mm"]  # frames every 10 ms: states 0, 10, ..., 100
    assert rcm[:5] == pytest.approx(list(d["rcm_error"][:50:10] * 1e3), rel=1e-5)
    assert rcm[5:] == [None] * 6
    assert data["runs"][0]["ghost"] is False
    assert any("no planned arm" in n for n in data["geometry"])


def test_view_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture):
    run = _run(tmp_path / "a.npz", n=20)
    with pytest.raises(ViewError, match="no such run file"):
        build_page([tmp_path / "missing.npz"])
    with pytest.raises(ViewError, match="html"):
        write_page([run], tmp_path / "page.txt")
    assert main(["view", str(run), "--html", str(tmp_path / "x.png")]) == 2
    (tmp_path / "d.html").mkdir()
    assert main(["view", str(run), "--html", str(tmp_path / "d.html")]) == 2
    d = dict(np.load(run))
    meta = json.loads(str(d.pop("meta")))
    meta["robot"] = "lwr4p"  # a name, not a robot record (a file from before records)
    meta["problem"].pop("robot", None)
    save_series(tmp_path / "old.npz", d, meta)
    with pytest.raises(ViewError, match="no robot record"):
        build_page([tmp_path / "old.npz"])
    assert main(["view", str(tmp_path / "nope.npz"), "--html", str(tmp_path / "x.html")]) == 2
    err = capsys.readouterr().err
    assert "no such run file" in err and "Traceback" not in err
    assert not (tmp_path / "x.html").exists()


def test_cli_view_writes_html_or_opens_the_browser(tmp_path: Path, monkeypatch, capsys):
    run = _run(tmp_path / "a.npz", n=50)
    out = tmp_path / "sub" / "page.html"
    assert main(["view", str(run), "--html", str(out), "--fps", "100"]) == 0
    assert len(_data(out.read_text())["times"]) == 6
    opened = []
    monkeypatch.setattr("webbrowser.open", lambda uri: opened.append(uri) or True)
    assert main(["view", str(run)]) == 0
    assert len(opened) == 1 and opened[0].startswith("file://") and opened[0].endswith(".html")
    page = Path(opened[0][len("file://"):])
    assert page.is_file() and "MeshCat" in page.read_text()
    assert str(page) in capsys.readouterr().out
    shutil.rmtree(page.parent)


# ---------------------------------------------------------------------------- a real browser
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _chromium() -> str | None:
    """A Chromium executable: $RCMKIT_CHROMIUM, chromium on PATH, or Debian's /usr/bin/chromium."""
    for c in (os.environ.get("RCMKIT_CHROMIUM"), shutil.which("chromium"),
              shutil.which("chromium-browser"), "/usr/bin/chromium"):
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    return None


def _not_blank(png: bytes) -> float:
    """Share of pixels that differ from their row's background (the left edge's colour)."""
    import io

    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    diff = np.abs(a - a[:, :1, :]).sum(axis=2)
    return float((diff > 40).mean())


def test_page_in_headless_chromium(tmp_path: Path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium found (set RCMKIT_CHROMIUM, or apt-get install chromium)")
    a = _run(tmp_path / "a.npz", n=2000, method="vprnn", amp=0.25)
    b = _run(tmp_path / "b.npz", n=2000, method="daqp", amp=0.15, dynamic=True)
    page = write_page([a, b], tmp_path / "view.html", fps=15)
    messages: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport={"width": 360, "height": 260})
            pg.on("console", lambda m: messages.append(f"{m.type}: {m.text}"))
            pg.on("pageerror", lambda e: messages.append(f"pageerror: {e}"))
            # Offline: every request but the page itself is refused.
            pg.route("**/*", lambda r: r.continue_() if r.request.url.startswith("file://")
                     else r.abort())
            pg.goto(page.as_uri(), wait_until="domcontentloaded")
            pg.wait_for_function("window.rcmkitView !== undefined", polling=100, timeout=60000)
            assert pg.evaluate("window.rcmkitView.runs") == 2
            F = pg.evaluate("window.rcmkitView.frames")
            assert F == 31
            canvas = pg.locator("canvas").first
            shot0 = canvas.screenshot()
            assert _not_blank(shot0) > 0.01, "the canvas shows nothing but background"
            assert "vprnn" in pg.inner_text("#runs") and "daqp (dynamic)" in pg.inner_text("#runs")
            pg.select_option("#speed", "0.1")  # 2 s of run: 20 s to play through
            pg.click("#play")
            pg.wait_for_function("window.rcmkitView.frame() > 1", polling=100, timeout=15000)
            assert pg.evaluate("window.rcmkitView.playing()")
            pg.keyboard.press("Space")  # pause (the space bar: no wait for the button to settle)
            assert not pg.evaluate("window.rcmkitView.playing()")
            slider = pg.locator("#slider")
            slider.fill(str(F // 2))
            assert pg.evaluate("window.rcmkitView.frame()") == F // 2
            assert not pg.evaluate("window.rcmkitView.playing()")
            assert pg.inner_text("#clock").startswith("t = 1.000 s")
            time.sleep(0.2)
            shot1 = canvas.screenshot()
            assert shot1 != shot0, "moving the slider did not change the picture"
        finally:
            browser.close()
    errors = [m for m in messages if m.startswith(("error", "pageerror"))]
    assert not errors, errors
