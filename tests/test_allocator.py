"""allocator.py: huge pages are asked for before torch is imported, a user's setting wins, and each
run records what it had."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from ppo_nerf import allocator
from ppo_nerf.engine.trainer import train


def test_kernel_mode_reads_the_bracketed_word(tmp_path):
    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert allocator.kernel_mode(f) == "madvise"
    f.write_text("[always] madvise never\n")
    assert allocator.kernel_mode(f) == "always"
    f.write_text("garbage\n")
    assert allocator.kernel_mode(f) is None
    assert allocator.kernel_mode(tmp_path / "missing") is None


def test_request_sets_the_default_and_a_users_setting_wins(monkeypatch, tmp_path):
    monkeypatch.delenv(allocator.VARIABLE, raising=False)
    allocator.request_huge_pages()
    assert allocator.huge_pages_state(tmp_path / "missing") == {allocator.VARIABLE: "1", "kernel_mode": None,
                                                                  "in_use": False}
    mode = tmp_path / "enabled"
    mode.write_text("always [madvise] never\n")
    assert allocator.huge_pages_state(mode)["in_use"]
    mode.write_text("always madvise [never]\n")
    assert not allocator.huge_pages_state(mode)["in_use"]
    monkeypatch.setenv(allocator.VARIABLE, "0")
    allocator.request_huge_pages()
    assert allocator.huge_pages_state(tmp_path / "missing")[allocator.VARIABLE] == "0"


def _variable_when_torch_is_imported(env_value: str | None) -> str:
    """Import the CLI in a fresh interpreter, then torch, and report the variable at the moment torch
    is first imported: torch reads it once, so that is the value its allocator gets."""
    probe = textwrap.dedent("""
        import importlib.abc, os, sys
        seen = []
        class Probe(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "torch" and not seen:
                    seen.append(os.environ.get("THP_MEM_ALLOC_ENABLE"))
                return None
        sys.meta_path.insert(0, Probe())
        import ppo_nerf.cli
        import torch  # where the CLI's own import did not: a command imports it later
        print(seen[0])
    """)
    env = {k: v for k, v in os.environ.items() if k != allocator.VARIABLE}
    if env_value is not None:
        env[allocator.VARIABLE] = env_value
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_the_cli_asks_before_torch_is_imported():
    assert _variable_when_torch_is_imported(None) == "1"
    assert _variable_when_torch_is_imported("0") == "0"


def test_a_run_records_whether_it_had_huge_pages(tiny_scene, tmp_path, small_config):
    run = tmp_path / "run"
    summary = train(small_config("ngp-occ", tiny_scene, 2), run, quiet=True)
    assert summary["huge_pages"] == allocator.huge_pages_state()["in_use"]
    lines = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [line["huge_pages"] for line in lines if "huge_pages" in line] == [allocator.huge_pages_state()]
