"""Serving a bundle from the command line, and the live preview of ``ppo-nerf train --view``.

The live preview is the same viewer page: training re-exports RUN/live-bundle every few seconds
(weights.bin first, manifest.json last) and the page, seeing ``"live": true``, polls the manifest
and reloads the weights whenever their checksum changes.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import webbrowser
from pathlib import Path
from typing import Optional

from ppo_nerf.checkpoints import list_checkpoints
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.scene_info import read_scene_info

from .export import FORMAT_VERSION, bundle_manifest, export_model, export_run, format_summary
from .server import BundleServer


def can_open_browser() -> bool:
    """A graphical session to open a browser in (never a console browser that would take the terminal)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def start_server(bundle: Path, host: str, port: int, fallback: bool = False) -> BundleServer:
    """A started server; with ``fallback`` a busy port is replaced by a free one."""
    try:
        return BundleServer(bundle, host=host, port=port).start()
    except PPONeRFError as e:
        if not fallback or "in use" not in str(e).lower():
            raise
        return BundleServer(bundle, host=host, port=0).start()


def check_host(host: str) -> None:
    """Fails early (before minutes of training) on an address that cannot be bound."""
    try:
        socket.getaddrinfo(host, None)
    except OSError as e:
        raise PPONeRFError(f"--host {host}: not an address of this machine ({e})") from None


BUNDLE_FOLDERS = {"neural": "bundle", "baked": "baked-bundle"}
"""Where ``view --run RUN`` keeps each kind of bundle, in the run folder."""


def bundle_for_run(run_dir: Path, quiet: bool = False, kind: str = "neural", bake=None) -> Path:
    """RUN/bundle (``kind`` neural) or RUN/baked-bundle (baked, with the BakeConfig ``bake``, the default's
    where None), (re-)exported where it is missing, of an older format or kind, or older than the run's
    latest checkpoint."""
    run_dir = Path(run_dir)
    bundle = run_dir / BUNDLE_FOLDERS[kind]
    ckpts = list_checkpoints(run_dir)
    manifest = bundle / "manifest.json"
    m = bundle_manifest(manifest) or {}
    current = m.get("format_version") == FORMAT_VERSION and m.get("kind", "neural") == kind
    if kind == "baked":
        from .bake import BakeConfig

        bake = bake or BakeConfig()
        f = m.get("field", {})
        # baked bundles of the first layout (the whole box), or of another colour than asked, are made again
        current = current and "dims" in f and ("sheen" in f) == (bake.colour != "diffuse")
    if not ckpts or not current or manifest.stat().st_mtime < ckpts[-1].stat().st_mtime:
        if kind == "baked":
            from .baked_bundle import export_baked_run

            summary = export_baked_run(run_dir, bundle, bake)
        else:
            summary = export_run(run_dir, bundle)
        if not quiet:
            print(format_summary(summary))
    return bundle


def serve_until_interrupted(bundle: Path, host: str = "127.0.0.1", port: int = 7007, open_browser: bool = True,
                            fallback: bool = False) -> None:
    server = start_server(bundle, host, port, fallback)
    print(f"viewer: {server.url}   (serving {bundle}; Ctrl-C to stop)", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"note: listening on {host}, reachable from other machines; the viewer's SHA-256 check of "
              f"weights.bin needs https or localhost (elsewhere it is skipped)", flush=True)
    if open_browser and can_open_browser():
        webbrowser.open(server.url)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        print("viewer stopped")
    finally:
        server.stop()


class LivePreview:
    """``on_step`` callback of the trainer: re-exports the model to RUN/live-bundle every ``every`` seconds."""

    def __init__(self, run_dir: Path, cfg, host: str = "127.0.0.1", port: int = 7007, every: float = 15.0,
                 open_browser: bool = True, linger: float = 3.0):
        self.run_dir = Path(run_dir)
        self.bundle = self.run_dir / "live-bundle"
        self.cfg = cfg
        self.host, self.port, self.every, self.open_browser, self.linger = host, port, every, open_browser, linger
        self.server: Optional[BundleServer] = None
        check_host(host)
        self.last = -float("inf")
        self.export_seconds = 0.0

    def export(self, step: int, model, live: bool = True) -> None:
        t = time.perf_counter()
        source = {"method": self.cfg.method, "checkpoint": None}
        # float16 while training: a quarter of the q8 export's time, and the page is on this machine
        export_model(model, read_scene_info(self.run_dir), self.cfg.background, self.bundle, step, source, live=live,
                     precision="f16")
        self.export_seconds += time.perf_counter() - t

    def __call__(self, step: int, model) -> None:
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        self.export(step, model)
        if self.server is None:
            self.server = start_server(self.bundle, self.host, self.port, fallback=True)
            print(f"\nlive viewer: {self.server.url}   (refreshes every {self.every:.0f} s of training)", flush=True)
            if self.open_browser and can_open_browser():
                webbrowser.open(self.server.url)

    def close(self) -> None:
        """Last export from the saved checkpoint (not live: the page stops polling), then stop serving."""
        if list_checkpoints(self.run_dir) and self.server is not None:
            export_run(self.run_dir, self.bundle)
            time.sleep(self.linger)  # an open page polls every 2 s: let it see the final, non-live manifest
        if self.server is not None:
            self.server.stop()
            print(f"live viewer stopped (exports took {self.export_seconds:.1f} s of training); view the run again "
                  f"with: ppo-nerf view --run {self.run_dir}")
