"""The WebGL2 viewer in headless Chromium (SwiftShader) against the PyTorch renderer of the same bundle.

Skipped with the reason where Playwright or Chromium is missing (.ci/run installs both).
"""

import hashlib
import io
import json
import shutil
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import single_camera
from ppo_nerf.eval.render import render_view
from ppo_nerf.web.bundle import decode_tensors, load_bundle, read_manifest, read_tensors
from ppo_nerf.web.server import BundleServer

from headless import browser_unavailable_reason, camera_hash, launch_another, open_browser, open_viewer

REASON = browser_unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no headless browser: {REASON}")
TIMEOUT = 240.0


MIN_PSNR = 35.0
"""Browser vs PyTorch, both precisions. q8 decodes to the same float16 table on both sides (checked exactly by
test_loader_decodes_like_pytorch), so it adds no error here: measured 120 dB (identical frames) for q8 and f16
on the tiny run in every mode, and 62.9-79.9 dB for lego's q8 bundle (f16 bundles: 56-81 dB, docs/web.md).
What remains is the GPU's float arithmetic, which can flip a PPO interval at the threshold: f16's margin."""


@pytest.fixture(scope="module")
def bundle(tiny_bundles):
    """The default export: q8."""
    return tiny_bundles["q8"]


@pytest.fixture(scope="module")
def bundle_f16(tiny_bundles):
    return tiny_bundles["f16"]


@pytest.fixture(scope="module")
def server(bundle):
    with BundleServer(bundle, port=0) as srv:
        yield srv


@pytest.fixture(scope="module")
def server_f16(bundle_f16):
    with BundleServer(bundle_f16, port=0) as srv:
        yield srv


@pytest.fixture(scope="module")
def browser():
    with open_browser() as b:
        yield b


def torch_render(bundle, mode, c2w, w, h, fov):
    _, model = load_bundle(bundle, mode)
    out = render_view(model, single_camera(torch.tensor(c2w, dtype=torch.float32).view(4, 4), w, h, fov), 0,
                      model.space, torch.tensor(read_manifest(bundle)["scene"]["background"]))
    return (out["rgb"].numpy() * 255 + 0.5).astype(np.uint8), float(out["samples_per_ray"].float().mean())


FRAME = (40, 30)
"""Width and height of the compared frames: not square, so a swapped axis would show."""


def browser_frame(browser, url: str, bundle, mode: str, **extra) -> tuple[dict, np.ndarray]:
    """The viewer's exact first frame of ``bundle`` (served at ``url``) from its default camera: its state and
    RGBA pixels."""
    m = read_manifest(bundle)
    page = open_viewer(browser, url + "index.html" + camera_hash(m["camera"]["c2w"], *FRAME, m["camera"]["fov_x"],
                                                                 mode, **extra))
    try:
        state = page.wait_ready(TIMEOUT)
        img = imageio.imread(io.BytesIO(page.snapshot_png()))
        state["policyWeights"] = page.page.evaluate("() => ppoNerf.policyWeights") if mode == "ppo" else None
    finally:
        page.page.close()
    return state, img


def pytorch_frame(bundle, mode: str) -> tuple[np.ndarray, float]:
    m = read_manifest(bundle)
    return torch_render(bundle, mode, m["camera"]["c2w"], *FRAME, m["camera"]["fov_x"])


def assert_like_pytorch(label: str, state: dict, img: np.ndarray, ref: np.ndarray, ref_spp: float) -> None:
    value = float(psnr(torch.from_numpy(img[..., :3] / 255.0), torch.from_numpy(ref / 255.0)))
    print(f"{label}: browser vs PyTorch {value:.2f} dB, samples/px {state['samplesPerPixel']:.3f} vs {ref_spp:.3f}")
    assert value >= MIN_PSNR, f"{label}: browser vs PyTorch PSNR {value:.2f} dB"
    assert abs(state["samplesPerPixel"] - ref_spp) <= 0.05 * ref_spp, (state["samplesPerPixel"], ref_spp)
    assert ref_spp > 0


def export_altered(run, folder, alter) -> object:
    """``run``'s model, changed in place by ``alter(model)``, exported (q8) to ``folder``."""
    from ppo_nerf.eval.scene_info import read_scene_info
    from ppo_nerf.pipeline import load_run
    from ppo_nerf.web.export import export_model

    cfg, model, step, _ = load_run(run, torch.device("cpu"))
    with torch.no_grad():
        alter(model)
    export_model(model, read_scene_info(run), cfg.background, folder, step, {"method": cfg.method})
    return folder


@pytest.mark.parametrize("precision, mode, policy", [
    ("q8", "ppo", "uniform"), ("q8", "ppo", "texture"), ("q8", "occupancy", "auto"), ("q8", "uniform", "auto"),
    ("f16", "ppo", "uniform"), ("f16", "uniform", "auto")])
def test_browser_frame_matches_pytorch(request, precision, browser, mode, policy, tmp_path):
    suffix = "_f16" if precision == "f16" else ""
    bundle, server = request.getfixturevalue(f"bundle{suffix}"), request.getfixturevalue(f"server{suffix}")
    state, img = browser_frame(browser, server.url, bundle, mode, policy=policy)
    if mode == "ppo":
        assert state["policyWeights"] == policy
    assert state["sampler"] == mode and (state["width"], state["height"]) == FRAME
    assert img.shape[:2] == FRAME[::-1]
    assert_like_pytorch(f"{precision} {mode} {policy}", state, img, *pytorch_frame(bundle, mode))


@pytest.fixture(scope="module")
def skipping_bundle(tiny_ppo_run, tmp_path_factory):
    """The tiny run with a policy that skips every even interval (output bias -20 there): its mask is not
    the gate, so a policy pass that ignores its weights, or outputs a constant, renders other samples."""
    def skip_even(model):
        model.agent.actor[-1].bias[0::2] = -20.0
        model.agent.actor[-1].bias[1::2] = 20.0

    return export_altered(tiny_ppo_run, tmp_path_factory.mktemp("skipping") / "bundle", skip_even)


@pytest.mark.parametrize("policy", ["uniform", "texture"])
def test_browser_policy_that_skips_intervals(skipping_bundle, browser, policy):
    with BundleServer(skipping_bundle, port=0) as server:
        state, img = browser_frame(browser, server.url, skipping_bundle, "ppo", policy=policy)
    ref, ref_spp = pytorch_frame(skipping_bundle, "ppo")
    _, gate_spp = pytorch_frame(skipping_bundle, "occupancy")
    assert 0 < ref_spp < 0.8 * gate_spp, (ref_spp, gate_spp)  # the mask is not the gate
    assert_like_pytorch(f"skipping policy ({policy})", state, img, ref, ref_spp)


@pytest.fixture(scope="module")
def room_bundle(tiny_environment_run, tmp_path_factory):
    """The unbounded room run's q8 bundle: contraction, far plane and the contracted bins in GLSL. After 40
    steps every cell is still occupied; half of them (at random) are emptied first, so that a cell looked up
    anywhere but where PyTorch looks changes the samples."""
    def empty_half(model):
        grid = model.grid
        grid.binary.copy_(torch.rand(grid.binary.shape, generator=torch.Generator().manual_seed(0)) < 0.5)

    return export_altered(tiny_environment_run, tmp_path_factory.mktemp("room_bundle") / "bundle", empty_half)


@pytest.mark.parametrize("mode", ["ppo", "occupancy", "uniform"])
def test_browser_renders_the_unbounded_room_like_pytorch(room_bundle, browser, mode):
    assert read_manifest(room_bundle)["scene"]["unbounded"] is True
    with BundleServer(room_bundle, port=0) as server:
        state, img = browser_frame(browser, server.url, room_bundle, mode)
    assert_like_pytorch(f"room {mode}", state, img, *pytorch_frame(room_bundle, mode))


@pytest.fixture(scope="module")
def proposal_bundle(tiny_proposal_run, tmp_path_factory):
    """The ngp-prop room run's q8 bundle: its occupancy grid distilled from the field at export."""
    return export_altered(tiny_proposal_run, tmp_path_factory.mktemp("prop_bundle") / "bundle", lambda model: None)


def test_browser_renders_a_proposal_runs_distilled_grid_like_pytorch(proposal_bundle, browser):
    assert "distilled" in read_manifest(proposal_bundle)["sampler"]["occupancy"]
    with BundleServer(proposal_bundle, port=0) as server:
        state, img = browser_frame(browser, server.url, proposal_bundle, "occupancy")
    assert_like_pytorch("proposal room occupancy", state, img, *pytorch_frame(proposal_bundle, "occupancy"))


def test_loader_decodes_like_pytorch(bundle, server, browser):
    """loader.js turns the int8 table into the very float16 bits web.bundle gives PyTorch (and the MLPs too)."""
    m = read_manifest(bundle)
    tensors = decode_tensors(m, read_tensors(bundle, m))
    names = ["field.encoding.params", "field.color_mlp.0.weight", "agent.actor.0.weight"]
    want = {n: hashlib.sha256(np.ascontiguousarray(tensors[n]).tobytes()).hexdigest() for n in names}
    page = browser.new_page()
    try:
        page.goto(server.url + "manifest.json")  # any page of the bundle's origin can import the loader
        got = page.evaluate("""async (names) => {
            const { fetchManifest, fetchWeights, Tensors } = await import("./loader.js");
            const m = await fetchManifest();
            const t = new Tensors(m, await fetchWeights(m));
            const hex = async (a) => Array.from(new Uint8Array(await crypto.subtle.digest("SHA-256", a)),
                                                (b) => b.toString(16).padStart(2, "0")).join("");
            const out = {};
            for (const n of names) out[n] = await hex(t.raw(n));
            return out;
        }""", names)
    finally:
        page.close()
    assert m["tensors"][names[0]]["dtype"] == "int8" and got == want


def test_overlay_heatmap_and_controls(bundle, server, browser, tmp_path):
    page = open_viewer(browser, server.url + "#scale=0.05&heatmap=1", viewport=(640, 480))
    try:
        page.wait_ready(TIMEOUT)
        p = page.page
        stats = p.inner_text("#stats")
        assert "ms" in stats and "fps" in stats and "samples/px" in stats and "ppo" in stats
        assert p.is_visible("#legend") and p.is_visible("#panel")
        assert p.eval_on_selector_all("#sampler option", "os => os.map(o => o.value)") == ["ppo", "occupancy", "uniform"]
        p.screenshot(path=str(tmp_path / "heat.png"))
        shot = imageio.imread(tmp_path / "heat.png")
        assert shot[..., :3].std() > 5  # not a blank page
        # a drag orbits the camera: the next frame is rendered from elsewhere
        before = p.evaluate("() => ppoNerf.snapshot()")
        p.mouse.move(100, 380)
        p.mouse.down()
        p.mouse.move(160, 390, steps=4)
        p.mouse.up()
        p.wait_for_function("(b) => ppoNerf.snapshot() !== b", arg=before, timeout=TIMEOUT * 1000)
        p.select_option("#sampler", "occupancy")
        p.wait_for_function("() => ppoNerf.sampler === 'occupancy'")
    finally:
        page.page.close()


def test_bad_url_camera_is_reported(server, browser):
    page = open_viewer(browser, server.url + "#c2w=1,2,3&w=10&h=10")
    try:
        with pytest.raises(Exception, match="c2w needs 16 finite numbers"):
            page.wait_ready(TIMEOUT)
        assert page.page.is_visible("#error")
    finally:
        page.page.close()


def assert_broken_copy_reported(bundle, browser, tmp_path, breaks, message):
    """Serve a copy of the bundle broken by ``breaks(folder)``; the page must show ``message``."""
    b = tmp_path / "b"
    shutil.copytree(bundle, b)
    breaks(b)
    with BundleServer(b, port=0) as srv:
        page = open_viewer(browser, srv.url)
        try:
            with pytest.raises(Exception, match=message):
                page.wait_ready(TIMEOUT)
            assert page.page.is_visible("#error")
        finally:
            page.page.close()


def test_v1_bundle_is_reported(bundle, browser, tmp_path):
    def make_v1(b):
        m = json.loads((b / "manifest.json").read_text())
        m["format_version"] = 1
        (b / "manifest.json").write_text(json.dumps(m))

    assert_broken_copy_reported(bundle, browser, tmp_path, make_v1,
                                r"manifest.json: a ppo-nerf-web bundle of format version 1, this viewer reads v3: "
                                r"re-export it with ppo-nerf export")


def test_corrupt_weights_are_reported(bundle, browser, tmp_path):
    def flip_a_byte(b):
        data = bytearray((b / "weights.bin").read_bytes())
        data[10] ^= 0xFF
        (b / "weights.bin").write_bytes(bytes(data))

    assert_broken_copy_reported(bundle, browser, tmp_path, flip_a_byte, "SHA-256 does not match")


def test_no_webgl2_message(server, browser):
    b = launch_another(browser, ["--disable-webgl", "--disable-3d-apis"])
    try:
        page = open_viewer(b, server.url)
        with pytest.raises(Exception, match="no WebGL2"):
            page.wait_ready(TIMEOUT)
        assert "WebGL2" in page.page.inner_text("#error")
    finally:
        b.close()


def test_live_bundle_reloads_when_reexported(tiny_ppo_run, browser, tmp_path):
    from ppo_nerf.pipeline import load_run
    from ppo_nerf.eval.scene_info import read_scene_info
    from ppo_nerf.web.export import export_model

    cfg, model, step, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    info = read_scene_info(tiny_ppo_run)
    b = tmp_path / "live"
    export_model(model, info, cfg.background, b, step, {"run": "test"}, live=True)
    with BundleServer(b, port=0) as srv:
        page = open_viewer(browser, srv.url + "#scale=0.1", viewport=(200, 150))
        try:
            page.wait_ready(TIMEOUT)
            with torch.no_grad():
                model.field.color_mlp[-1].bias.add_(1.0)
            export_model(model, info, cfg.background, b, step + 1, {"run": "test"}, live=True)
            page.page.wait_for_function(f"() => ppoNerf.step === {step + 1}", timeout=TIMEOUT * 1000)
            assert "(training)" in page.page.inner_text("#stats")
            # the end of training: a final non-live export with the same weights stops the polling
            export_model(model, info, cfg.background, b, step + 1, {"run": "test"}, live=False)
            page.page.wait_for_function("() => document.getElementById('stats').textContent.includes('training ended')",
                                        timeout=TIMEOUT * 1000)
        finally:
            page.page.close()


def test_missing_module_is_reported(bundle, browser, tmp_path):
    assert_broken_copy_reported(bundle, browser, tmp_path, lambda b: (b / "renderer.js").unlink(), "could not be loaded")


def test_file_url_says_to_use_a_server(bundle, browser):
    page = open_viewer(browser, (bundle / "index.html").as_uri())
    try:
        with pytest.raises(Exception, match="through a web server"):
            page.wait_ready(TIMEOUT)
    finally:
        page.page.close()


def drag(p, start, steps, dx=6, dy=1, pause_ms=40):
    """A mouse drag over the canvas: `steps` moves of (dx, dy) pixels, `pause_ms` apart."""
    p.mouse.move(*start)
    p.mouse.down()
    for i in range(1, steps + 1):
        p.mouse.move(start[0] + i * dx, start[1] + i * dy)
        p.wait_for_timeout(pause_ms)
    p.mouse.up()


RECORD_FRAMES = """() => { window.__frames = [];
  ppoNerf.viewer.on('frame', (s) => __frames.push({kind: s.kind, scale: s.renderScale, acc: s.accumulated})); }"""


def test_budget_lowers_the_resolution_while_dragging_and_restores_it(bundle, server, browser):
    # a 1 ms budget that no frame here can hold: while the camera moves, frames fall to the minimum scale
    page = open_viewer(browser, server.url + "#scale=0.1&budget=1&minscale=0.25&accum=2", viewport=(400, 300))
    p = page.page
    try:
        page.wait_ready(TIMEOUT)
        assert p.evaluate("() => [ppoNerf.renderScale, ppoNerf.frameBudgetMs, ppoNerf.timer]") == [1, 1, "gpu"]
        p.evaluate(RECORD_FRAMES)
        drag(p, (60, 240), steps=6)  # below the panel
        p.wait_for_function("() => ppoNerf.accumulated === 2 && ppoNerf.renderScale === 1", timeout=TIMEOUT * 1000)
        frames = p.evaluate("() => __frames")
        state = p.evaluate("() => ({ms: ppoNerf.interactiveMs, over: ppoNerf.overBudget, w: ppoNerf.width})")
        stats = p.inner_text("#stats")
    finally:
        p.close()
    moving = [f for f in frames if f["kind"] == "interactive"]
    assert moving and all(f["scale"] == 0.25 and f["acc"] == 0 for f in moving), frames
    # still again: the full-resolution frame, then one jittered frame averaged in
    assert [f["kind"] for f in frames[-2:]] == ["full", "jitter"] and frames[-1]["acc"] == 2, frames
    assert state["ms"] > 1 and state["over"] and state["w"] == 40
    assert "over budget" in stats and "2/2 frames" in stats


def test_accumulation_converges_to_an_antialiased_frame(bundle, server, browser):
    m = read_manifest(bundle)
    c2w, fov = m["camera"]["c2w"], m["camera"]["fov_x"]
    w, h, k = 40, 30, 4
    page = open_viewer(browser, server.url + "index.html" + camera_hash(c2w, w, h, fov, "ppo", accum=8))
    try:
        page.wait_ready(TIMEOUT)
        page.page.wait_for_function("() => ppoNerf.accumulated === 8", timeout=TIMEOUT * 1000)
        img = imageio.imread(io.BytesIO(page.snapshot_png()))[..., :3] / 255.0
    finally:
        page.page.close()
    # the anti-aliased reference: PyTorch at 4x4 samples per pixel, box-filtered
    fine, _ = torch_render(bundle, "ppo", c2w, w * k, h * k, fov)
    ref = fine.reshape(h, k, w, k, 3).astype(np.float64).mean(axis=(1, 3)) / 255.0
    single, _ = torch_render(bundle, "ppo", c2w, w, h, fov)
    p_acc = float(psnr(torch.from_numpy(img), torch.from_numpy(ref)))
    p_one = float(psnr(torch.from_numpy(single / 255.0), torch.from_numpy(ref)))
    assert p_acc >= p_one, (p_acc, p_one)


def test_context_loss_and_restore(bundle, server, browser):
    m = read_manifest(bundle)
    url = server.url + "index.html" + camera_hash(m["camera"]["c2w"], 40, 30, m["camera"]["fov_x"], "occupancy",
                                                  timer="wall")
    page = open_viewer(browser, url)
    p = page.page
    try:
        page.wait_ready(TIMEOUT)
        assert p.evaluate("() => ppoNerf.timer") == "wall"
        before = page.snapshot_png()
        frames = p.evaluate("() => ppoNerf.frames")
        p.evaluate("""async (ms) => {
          const v = ppoNerf.viewer;
          const ext = v.gl.getExtension('WEBGL_lose_context');
          const within = (promise, what) => Promise.race([promise, new Promise((_, no) => setTimeout(() => no(new Error(what)), ms))]);
          const lost = new Promise((r) => v.on('contextlost', r));
          ext.loseContext();
          await within(lost, 'no contextlost');
          // restoring from within the lost event's dispatch is refused: Chrome allows it once the event is handled
          await new Promise((r) => setTimeout(r, 0));
          const restored = new Promise((r) => v.on('contextrestored', r));
          ext.restoreContext();
          await within(restored, 'no contextrestored');
        }""", TIMEOUT * 1000)
        p.wait_for_function(f"() => ppoNerf.frames > {frames} && ppoNerf.accumulated === 1", timeout=TIMEOUT * 1000)
        after = page.snapshot_png()
        assert p.evaluate("() => ppoNerf.error") is None
    finally:
        p.close()
    a, b = (imageio.imread(io.BytesIO(x)) for x in (before, after))
    assert a.shape == b.shape and np.array_equal(a, b)


def test_policy_per_block(bundle, server, browser):
    m = read_manifest(bundle)
    c2w, fov = m["camera"]["c2w"], m["camera"]["fov_x"]
    w, h = 40, 30
    ref, ref_spp = torch_render(bundle, "ppo", c2w, w, h, fov)
    page = open_viewer(browser, server.url + "index.html" + camera_hash(c2w, w, h, fov, "ppo", block=2, dilate=2))
    try:
        state = page.wait_ready(TIMEOUT)
        img = imageio.imread(io.BytesIO(page.snapshot_png()))[..., :3]
    finally:
        page.page.close()
    value = float(psnr(torch.from_numpy(img / 255.0), torch.from_numpy(ref / 255.0)))
    # the dilated mask evaluates at least what the per-pixel policy does, so the image stays close
    assert value >= 30.0, value
    assert state["samplesPerPixel"] >= 0.95 * ref_spp, (state["samplesPerPixel"], ref_spp)


FRAME_BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "frame_benchmark.js"
"""The frame-time benchmark of benchmarks/browser_frame_time.py: injected into the page, not shipped."""


def test_injected_frame_benchmark_times_whole_frames(bundle, server, browser):
    m = read_manifest(bundle)
    c2w, fov = m["camera"]["c2w"], m["camera"]["fov_x"]
    w, h = FRAME
    ref, ref_spp = torch_render(bundle, "occupancy", c2w, w, h, fov)
    page = open_viewer(browser, server.url + "index.html" + camera_hash(c2w, w, h, fov, "ppo"))
    try:
        page.wait_ready(TIMEOUT)
        assert page.page.evaluate("() => !('benchmark' in ppoNerf) && !('benchmark' in ppoNerf.viewer)")
        page.page.add_script_tag(content=FRAME_BENCHMARK.read_text())
        r = page.page.evaluate("() => ppoNerfFrameBenchmark(3, 'occupancy')")
        img = imageio.imread(io.BytesIO(page.snapshot_png()))[..., :3]
        state = page.state()
    finally:
        page.page.close()
    assert r["sampler"] == "occupancy" and (r["width"], r["height"]) == (w, h) and len(r["framesMs"]) == 3
    assert all(ms > 0 for ms in r["framesMs"]) and min(r["framesMs"]) <= r["medianMs"] <= max(r["framesMs"])
    assert abs(r["samplesPerPixel"] - ref_spp) <= 0.05 * ref_spp, (r["samplesPerPixel"], ref_spp)
    # the last frame stays on screen: the exact frame of this camera
    assert float(psnr(torch.from_numpy(img / 255.0), torch.from_numpy(ref / 255.0))) >= MIN_PSNR
    assert state["sampler"] == "occupancy"


def test_embed_page_with_two_viewers(bundle, server, browser):
    page = open_viewer(browser, server.url + "embed.html#scale=0.1&accum=1", viewport=(1000, 700))
    p = page.page
    try:
        p.wait_for_function("() => window.viewers && viewers.a.isReady && viewers.b.isReady", timeout=TIMEOUT * 1000)
        frame = p.frame_locator("#frame")
        p.wait_for_function("() => document.getElementById('frame').contentWindow.ppoNerf?.ready",
                            timeout=TIMEOUT * 1000)
        assert p.evaluate("() => [viewers.a.sampler, viewers.b.sampler, viewers.a.error, viewers.b.error]") == \
            ["ppo", "occupancy", None, None]
        assert frame.locator("#overlay").is_hidden()
        # the camera API and events: the left viewer orbits, the right one follows
        p.evaluate("""() => new Promise((resolve) => {
          const n = viewers.b.stats.frames;
          viewers.b.on('frame', () => { if (viewers.b.stats.frames > n) resolve(); });
          viewers.a.orbit(40, 0);
        })""")
        ca, cb = p.evaluate("() => [viewers.a.getCamera().c2w, viewers.b.getCamera().c2w]")
        assert np.allclose(ca, cb)
        # transparent: premultiplied colour with the scene's opacity as alpha, so the page shows where it is empty
        pixels = p.evaluate("""() => [viewers.a, viewers.b].map((v) => {
          const gl = v.gl, w = gl.drawingBufferWidth, h = gl.drawingBufferHeight, px = new Uint8Array(w * h * 4);
          gl.bindFramebuffer(gl.FRAMEBUFFER, null);
          gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
          return Array.from(px); })""")
        a, b = (np.array(x).reshape(-1, 4) for x in pixels)
        assert a[:, 3].min() < 128 and (a[:, :3] <= a[:, 3:] + 1).all()
        assert (b[:, 3] == 255).all()
    finally:
        p.close()
