"""Drive the viewer in headless Chromium (Python Playwright): open a tab, wait for a frame, read it back.

Scaffolding, not the product: used by the browser tests (``from headless import ...``, pytest puts
tests/ on the path) and by the browser scripts in benchmarks/ (which put tests/ on the path), and not
installed with the package. Needs the ``browser`` extra
(``pip install -e ".[browser]"``) and a Chromium: Debian's ``/usr/bin/chromium`` by default, or the
one named by ``PPO_NERF_CHROMIUM``. Rendering is on the CPU through SwiftShader unless the machine
has a GPU that Chromium will use.
"""

from __future__ import annotations

import base64
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional, Sequence

from ppo_nerf.errors import PPONeRFError

CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist", "--disable-gpu-watchdog", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic", "--disable-default-apps",
    "--disable-extensions", "--mute-audio",
]
"""SwiftShader WebGL2 without a display; no network of its own (this machine's is closed), and no GPU
watchdog: a uniform-sampler frame on a CPU takes seconds."""

GPU_CHROMIUM_ARGS = [a for a in CHROMIUM_ARGS if "swiftshader" not in a] + [
    "--use-gl=angle", "--use-angle=gl-egl", "--enable-gpu", "--enable-gpu-rasterization",
]
"""Hardware WebGL2 without a display: ANGLE on the GPU's EGL driver (headless: no X server needed). Only for
machines with a GPU (benchmarks/gpu_browser_protocol.sh); ``PPO_NERF_ANGLE`` picks another ANGLE backend
(``vulkan``)."""


def chromium_path() -> Optional[str]:
    """The Chromium binary to use, or None where there is none."""
    for candidate in (os.environ.get("PPO_NERF_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser"), shutil.which("google-chrome")):
        if candidate and Path(candidate).is_file():
            return candidate
    return None


def browser_unavailable_reason() -> Optional[str]:
    """Why no browser test can run here (None where one can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Python Playwright is not installed (pip install -e '.[browser]')"
    if chromium_path() is None:
        return "no Chromium found (apt-get install -y chromium, or set PPO_NERF_CHROMIUM)"
    return None


def camera_hash(c2w: Sequence[float], width: int, height: int, fov_x: float, sampler: str, **extra) -> str:
    """The viewer's URL fragment for an exact camera."""
    parts = [f"c2w={','.join(f'{float(v):.9g}' for v in c2w)}", f"w={width}", f"h={height}",
             f"fovx={fov_x:.12g}", f"sampler={sampler}"]
    parts += [f"{k}={v}" for k, v in extra.items()]
    return "#" + "&".join(parts)


class ViewerPage:
    """One open viewer tab."""

    def __init__(self, page, console: list[str]):
        self.page = page
        self.console = console

    def wait_ready(self, timeout_s: float) -> dict:
        self.page.wait_for_function("() => window.ppoNerf && (window.ppoNerf.ready || window.ppoNerf.error)",
                                    timeout=timeout_s * 1000)
        state = self.state()
        if state["error"]:
            raise PPONeRFError(f"viewer: {state['error']}")
        return state

    def state(self) -> dict:
        return self.page.evaluate("() => ({ready: ppoNerf.ready, error: ppoNerf.error, frameMs: ppoNerf.frameMs,"
                                  " samplesPerPixel: ppoNerf.samplesPerPixel, sampler: ppoNerf.sampler,"
                                  " width: ppoNerf.width, height: ppoNerf.height})")

    def snapshot_png(self) -> bytes:
        url = self.page.evaluate("() => ppoNerf.snapshot()")
        return base64.b64decode(url.split(",", 1)[1])

    def screenshot(self, path: Path) -> None:
        self.page.screenshot(path=str(path))


def chromium_args(gpu: bool = False) -> list[str]:
    """SwiftShader's flags, or (gpu) the hardware ones with $PPO_NERF_ANGLE as the ANGLE backend where set."""
    if not gpu:
        return list(CHROMIUM_ARGS)
    angle = os.environ.get("PPO_NERF_ANGLE")
    return [a for a in GPU_CHROMIUM_ARGS if not (angle and a.startswith("--use-angle="))] + (
        [f"--use-angle={angle}"] if angle else [])


@contextmanager
def open_browser(extra_args: Sequence[str] = (), gpu: bool = False) -> Iterator[object]:
    """A headless Chromium (Playwright ``Browser``), on SwiftShader or (gpu) on the GPU; raises PPONeRFError
    where none can start."""
    reason = browser_unavailable_reason()
    if reason:
        raise PPONeRFError(reason)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), headless=True,
                                     args=chromium_args(gpu) + list(extra_args))
        try:
            yield browser
        finally:
            browser.close()


def open_viewer(browser, url: str, viewport: tuple[int, int] = (800, 600)) -> ViewerPage:
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    console: list[str] = []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
    page.goto(url)
    return ViewerPage(page, console)


def launch_another(browser, extra_args: Sequence[str] = ()):
    """A second Chromium from the same Playwright session (one with other flags); close it yourself."""
    return browser.browser_type.launch(executable_path=chromium_path(), headless=True,
                                       args=CHROMIUM_ARGS + list(extra_args))
