"""The benchmark's child processes: each preset trains (``python -m ppo_nerf train``) and then
evaluates (``python -m ppo_nerf eval``) in a process of its own, so its peak memory is its own. The
parent only watches: it polls the child's files for progress and reads its peak memory."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from ppo_nerf.bench.records import read_jsonl
from ppo_nerf.eval.memory import rss_to_mb

# The training child: `ppo_nerf.cli.main(argv)` in a process of its own, then its own peaks to a JSON
# file. CUDA max allocated can only be read inside the process that allocated. Under torchrun
# (bench --nproc N) every rank runs it and rank 0 reports.
TRAIN_WRAPPER = r"""
import json, os, resource, sys
from ppo_nerf.cli import main
report, argv = sys.argv[1], sys.argv[2:]
code = main(argv)
if os.environ.get("RANK", "0") != "0":
    raise SystemExit(code)
peak = {"ru_maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "cuda_max_allocated_mb": None}
torch = sys.modules.get("torch")
if torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized():
    peak["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
with open(report, "w") as f:
    json.dump(peak, f)
raise SystemExit(code)
"""


@dataclass
class ChildResult:
    """How a child process ended."""

    returncode: int
    """The child's exit code."""
    seconds: float
    """Wall-clock seconds from start to exit."""
    max_rss_mb: Optional[float]
    """The child's peak resident set size from wait4 (None where the platform has no wait4)."""


def last_error_line(log_path: Path) -> Optional[str]:
    """The child's one-line error (``ppo-nerf CMD: error: ...``), else its last non-empty line."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return None
    lines = [l.strip() for l in text.replace("\r", "\n").splitlines() if l.strip()]
    for line in reversed(lines):
        if ": error: " in line or "Error" in line.split(":")[0]:
            return line[:500]
    return lines[-1][:500] if lines else None


def _stop(proc: subprocess.Popen) -> None:
    """After an interrupt. A Ctrl-C in the terminal reached the child too, and a trainer saves its last
    step on SIGINT: give it time to do so, then ask once more, then kill it."""
    for action, wait in ((None, 10), (signal.SIGINT, 60), (signal.SIGKILL, None)):
        if proc.poll() is not None:
            break
        if action is not None:
            proc.send_signal(action)
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            pass


def run_child(cmd: list[str], log_path: Path, on_poll: Optional[Callable[[float], None]] = None,
              poll_seconds: float = 3.0, env: Optional[dict] = None) -> ChildResult:
    """Runs ``cmd`` with stdout and stderr into ``log_path``; calls ``on_poll(elapsed)`` every
    ``poll_seconds`` while it runs. The child's peak RSS comes from ``wait4`` (this child alone)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        log.write("+ " + " ".join(cmd) + "\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        try:
            next_poll = t0 + poll_seconds
            while True:
                if hasattr(os, "wait4"):
                    pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                    if pid == proc.pid:
                        proc.returncode = os.waitstatus_to_exitcode(status)
                        max_rss = rss_to_mb(usage.ru_maxrss)
                        break
                elif proc.poll() is not None:
                    max_rss = None
                    break
                now = time.perf_counter()
                if on_poll is not None and now >= next_poll:
                    on_poll(now - t0)
                    next_poll = now + poll_seconds
                time.sleep(min(0.2, poll_seconds))
        except BaseException:
            _stop(proc)
            raise
    return ChildResult(proc.returncode, time.perf_counter() - t0, max_rss)


def train_peak_memory(child: ChildResult, peak_file: Path) -> dict:
    """The training columns of peak memory: CUDA max allocated where the child used a GPU (it wrote it
    to ``peak_file``), else its peak RSS."""
    try:
        child_peak = json.loads(peak_file.read_text())
    except (OSError, json.JSONDecodeError):
        child_peak = {}
    rss = child.max_rss_mb
    if rss is None and child_peak.get("ru_maxrss") is not None:
        rss = rss_to_mb(child_peak["ru_maxrss"])
    cuda_peak = child_peak.get("cuda_max_allocated_mb")
    return {"train_peak_rss_mb": rss,
            "train_peak_memory_mb": cuda_peak if cuda_peak is not None else rss,
            "train_peak_memory_kind": "cuda_max_allocated" if cuda_peak is not None else "cpu_rss"}


class TrainProgress:
    """Polled while a preset trains: one line per new validation PSNR in the child's log, else a
    heartbeat every 30 s."""

    def __init__(self, tag: str, run_dir: Path, print_fn: Callable[[str], None], max_time: Optional[float],
                 max_steps: Optional[int]):
        self.tag, self.run_dir, self.print_fn = tag, run_dir, print_fn
        self.goal = f"/{max_time:g} s" if max_time is not None else ""
        self.step_goal = f"/{max_steps}" if max_steps is not None else ""
        self.seen_val, self.printed = None, -1e9

    def __call__(self, elapsed: float) -> None:
        log = read_jsonl(self.run_dir / "train_log.jsonl")
        steps = [r for r in log if "step" in r and "loss" in r]
        vals = [r for r in log if "val_psnr" in r]
        val_key = vals[-1]["step"] if vals else None
        if val_key == self.seen_val and elapsed - self.printed < 30:
            return
        self.seen_val, self.printed = val_key, elapsed
        stxt = (f"step {steps[-1]['step']}{self.step_goal}, train PSNR {steps[-1]['psnr']:.2f} dB" if steps
                else "starting")
        vtxt = (f"val PSNR {vals[-1]['val_psnr']:.2f} dB at {vals[-1]['time']:.0f} s" if vals
                else "no validation yet")
        self.print_fn(f"{self.tag}: {elapsed:.0f}{self.goal} s elapsed, {stxt}, {vtxt}")


class EvalProgress:
    """Polled while a preset evaluates: the views rendered so far, every 30 s."""

    def __init__(self, tag: str, log_path: Path, print_fn: Callable[[str], None]):
        self.tag, self.log_path, self.print_fn = tag, log_path, print_fn
        self.printed = 0.0

    def __call__(self, elapsed: float) -> None:
        if elapsed - self.printed < 30:
            return
        self.printed = elapsed
        try:
            done = sum(1 for l in self.log_path.read_text(errors="replace").splitlines()
                       if l.startswith("  ") and ": PSNR " in l)
        except OSError:
            done = 0
        self.print_fn(f"{self.tag}: evaluating, {elapsed:.0f} s elapsed, {done} views rendered")
