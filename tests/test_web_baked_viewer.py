"""The baked bundle in headless Chromium (SwiftShader) against its PyTorch reference march
(web/baked_render.py); the viewer picks the baked or the neural renderer from the manifest's kind."""

import io
import shutil

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import single_camera
from ppo_nerf.web.bake import BakeConfig
from ppo_nerf.web.baked_bundle import export_baked_run, load_baked
from ppo_nerf.web.baked_render import render_baked
from ppo_nerf.web.bundle import read_manifest
from ppo_nerf.web.server import BundleServer

from headless import browser_unavailable_reason, camera_hash, open_browser, open_viewer

REASON = browser_unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no headless browser: {REASON}")
TIMEOUT = 240.0
MIN_PSNR = 40.0
"""Browser vs the baked reference: the issue's parity target (the march reads integers and a shared alpha
table, so only a jump's float rounding can differ)."""
FRAME = (40, 30)


@pytest.fixture(scope="module")
def baked(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked_view") / "bundle"
    export_baked_run(tiny_ppo_run, out, BakeConfig(resolution=32))
    return out


@pytest.fixture(scope="module")
def baked_diffuse(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked_view_diffuse") / "bundle"
    export_baked_run(tiny_ppo_run, out, BakeConfig(resolution=32, colour="diffuse"))
    return out


@pytest.fixture(scope="module")
def baked_room(tiny_environment_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked_view_room") / "bundle"
    export_baked_run(tiny_environment_run, out, BakeConfig(resolution=32))
    return out


@pytest.fixture(scope="module")
def browser():
    with open_browser() as b:
        yield b


def frame(browser, bundle, **extra):
    """The viewer's exact first frame of ``bundle`` from its default camera, with the bundle's own sampler."""
    m = read_manifest(bundle)
    with BundleServer(bundle, port=0) as server:
        page = open_viewer(browser, server.url + "index.html" + camera_hash(m["camera"]["c2w"], *FRAME,
                                                                              m["camera"]["fov_x"], m["sampler"]["kind"],
                                                                              **extra))
        try:
            state = page.wait_ready(TIMEOUT)
            img = imageio.imread(io.BytesIO(page.snapshot_png()))
        finally:
            page.page.close()
    return state, img


@pytest.mark.parametrize("colour", ["sh1-grey", "diffuse", "room"])
def test_browser_matches_the_baked_reference(baked, baked_diffuse, baked_room, browser, colour):
    """On lego-like bounded bundles of each colour rule, and on an unbounded one (the room: its contracted
    lattice and the skipping march)."""
    bundle = {"sh1-grey": baked, "diffuse": baked_diffuse, "room": baked_room}[colour]
    assert ("sheen" in read_manifest(bundle)["field"]) == (colour != "diffuse")
    assert read_manifest(bundle)["scene"]["unbounded"] == (colour == "room")
    state, img = frame(browser, bundle)
    assert state["sampler"] == "baked" and (state["width"], state["height"]) == FRAME
    m, scene = load_baked(bundle)
    ref = render_baked(scene, single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), *FRAME, m["camera"]["fov_x"]), 0)
    ref_img = (ref["rgb"].numpy() * 255 + 0.5).astype(np.uint8)
    value = float(psnr(torch.from_numpy(img[..., :3] / 255.0), torch.from_numpy(ref_img / 255.0)))
    spp = float(ref["samples_per_ray"].mean())
    print(f"baked {colour}: browser vs PyTorch {value:.2f} dB, fetches/px {state['samplesPerPixel']:.3f} vs {spp:.3f}")
    assert value >= MIN_PSNR
    assert spp > 0 and abs(state["samplesPerPixel"] - spp) <= 0.05 * spp


def test_viewer_picks_the_renderer_from_the_manifest(baked, tiny_bundles, browser, tmp_path):
    """The same page shows a neural bundle with its PPO sampler, the baked one with the baked pass; an
    unknown kind is one line on the page."""
    neural, _ = frame(browser, tiny_bundles["q8"])
    assert neural["sampler"] == "ppo"
    b = tmp_path / "b"
    shutil.copytree(baked, b)
    text = (b / "manifest.json").read_text().replace('"kind": "baked"', '"kind": "octree"')
    (b / "manifest.json").write_text(text)
    with pytest.raises(Exception, match="bundle kind octree is not one this viewer reads"):
        frame(browser, b)


def test_corrupt_baked_weights_are_reported(baked, browser, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(baked, b)
    data = bytearray((b / "weights.bin").read_bytes())
    data[10] ^= 0xFF
    (b / "weights.bin").write_bytes(bytes(data))
    with pytest.raises(Exception, match="SHA-256 does not match"):
        frame(browser, b)
