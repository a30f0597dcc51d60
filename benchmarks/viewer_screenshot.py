"""A screenshot of the WebGL2 viewer, page and controls included, on a run's exported bundle.

    python benchmarks/viewer_screenshot.py RUN OUT.png [--mode ppo|occupancy|uniform] [--size 320]
                                          [--format neural|baked] [--bake-resolution 256]

Exports RUN (q8, or baked with ``--format baked``) to a temporary folder, serves it, opens the viewer in headless Chromium (SwiftShader
here; the page is the one `ppo-nerf view` serves) at the run's first training camera, waits for the
exact first frame and saves the page. docs/captures.md shows the room scene's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from ppo_nerf.web.bake import BakeConfig
from ppo_nerf.web.baked_bundle import export_baked_run
from ppo_nerf.web.bundle import read_manifest
from ppo_nerf.web.export import export_run
from ppo_nerf.web.server import BundleServer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from headless import camera_hash, open_browser, open_viewer  # noqa: E402  (the Playwright driver: tests/headless.py)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("output", type=Path)
    ap.add_argument("--mode", default=None, help="sampler mode (default: the bundle's own)")
    ap.add_argument("--size", type=int, default=320, help="frame width = height in pixels")
    ap.add_argument("--format", choices=["neural", "baked"], default="neural", help="which bundle to export")
    ap.add_argument("--bake-resolution", type=int, default=BakeConfig.resolution, help="--format baked: voxels a side")
    ap.add_argument("--timeout", type=float, default=600.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bundle = Path(tmp) / "bundle"
        if args.format == "baked":
            export_baked_run(args.run, bundle, BakeConfig(resolution=args.bake_resolution))
        else:
            export_run(args.run, bundle)
        m = read_manifest(bundle)
        mode = args.mode or m["sampler"]["kind"]
        cam = m["camera"]
        with BundleServer(bundle, port=0) as server, open_browser() as browser:
            url = server.url + "index.html" + camera_hash(cam["c2w"], args.size, args.size, cam["fov_x"], mode)
            page = open_viewer(browser, url, viewport=(max(800, args.size + 360), max(600, args.size + 160)))
            state = page.wait_ready(args.timeout)
            args.output.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(args.output)
    print(f"{args.output}: {args.format} {mode}, {state['width']}x{state['height']}, "
          f"{state['samplesPerPixel']:.1f} samples/px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
