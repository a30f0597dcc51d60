"""`ppo-nerf bench`: train and evaluate presets side by side under one budget, then tabulate and plot.

Every preset is trained in its own process, one after another, then evaluated on the test split
in another (:mod:`ppo_nerf.bench.children`). The run writes

    OUT/results.json       every number, with the machine, device, torch, git commit and command
                           (its keys: :mod:`ppo_nerf.bench.schema`)
    OUT/results.md         Table 2 and Table 3 in the paper's shape (:mod:`ppo_nerf.bench.report`)
    OUT/figures/*.png      Figures 4-7 of the paper, PSNR against training time, samples per pixel
                           (:mod:`ppo_nerf.bench.figures`)
    OUT/runs/PRESET/       each run folder (train.log: the child's output; eval/test.json, images)

A preset whose training or evaluation fails gets ``"error"`` in results.json; the others still
run, and the command exits non-zero at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

from ppo_nerf.bench.children import (TRAIN_WRAPPER, EvalProgress, TrainProgress, last_error_line, run_child,
                                     train_peak_memory)
from ppo_nerf.bench.machine import device_info, git_commit, machine_info
from ppo_nerf.bench.records import fill_eval, fill_train
from ppo_nerf.bench.report import results_markdown, summary_table
from ppo_nerf.bench.schema import PAPER, SCHEMA_VERSION, empty_record, fmt
from ppo_nerf.errors import DatasetError, PPONeRFError
from ppo_nerf.files import atomic_write_text, write_json

PrintFn = Callable[[str], None]


def parse_presets(text: str | Sequence[str]) -> list[str]:
    """``"a,b,c"`` -> ``["a", "b", "c"]``; unknown, empty or repeated names are a PPONeRFError."""
    from ppo_nerf.configs import PRESETS

    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text)]
    names = [n for n in names if n]
    if not names:
        raise PPONeRFError(f"--presets: no preset named; choose from {', '.join(sorted(PRESETS))}")
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise PPONeRFError(f"--presets: unknown preset{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
                           f"choose from {', '.join(sorted(PRESETS))}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise PPONeRFError(f"--presets: {', '.join(repeated)} named more than once")
    return names


def check_arguments(data: Path, max_time: Optional[float], max_steps: Optional[int], eval_views: Optional[int],
                    downscale: int) -> None:
    """Every argument error in one line, before any child starts (of the dataset, the train split's JSON only)."""
    if max_time is not None and max_steps is not None:
        raise PPONeRFError("give --max-time or --max-steps, not both")
    if max_time is not None and not max_time > 0:
        raise PPONeRFError(f"--max-time must be positive, got {max_time}")
    for flag, v in (("--max-steps", max_steps), ("--eval-views", eval_views), ("--downscale", downscale)):
        if v is not None and (not isinstance(v, int) or v < 1):
            raise PPONeRFError(f"{flag} must be a positive integer, got {v!r}")
    if not data.is_dir():
        raise DatasetError(f"{data}: dataset folder not found" if not data.exists() else f"{data}: not a folder")
    if not (data / "transforms_train.json").is_file() and not (data / "transforms.json").is_file():
        raise DatasetError(f"{data}: no transforms file (looked for transforms_train.json and transforms.json)")


def _budget(max_time: Optional[float], max_steps: Optional[int]) -> dict:
    return {"max_time": max_time, "max_steps": max_steps,
            "kind": "time" if max_time is not None else "steps" if max_steps is not None else "preset default"}


def new_results(names: list[str], data: Path, downscale: int, budget: dict, eval_views: Optional[int], dev,
                device: str, argv: list[str]) -> dict:
    """results.json before any preset ran: the facts of the run, and a pending record per preset."""
    import torch

    return {
        "schema_version": SCHEMA_VERSION, "command": " ".join(argv), "argv": argv, "machine": machine_info(),
        "device": {**device_info(dev), "requested": device}, "torch": torch.__version__, "git_commit": git_commit(),
        "data": str(data), "downscale": downscale, "budget": budget, "eval_views": eval_views,
        "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"), "finished_at": None,
        "wall_seconds": None, "reference_preset": "nerf" if "nerf" in names else names[0], "paper": PAPER,
        "presets": [empty_record(n) for n in names], "figures": [], "figures_skipped": None,
    }


class _PresetRunner:
    """Trains and evaluates one preset after another in child processes, filling their records."""

    def __init__(self, out: Path, data: Path, downscale: int, dev, seed: int, budget: dict,
                 eval_views: Optional[int], poll_seconds: float, print_fn: PrintFn, nproc: int = 1):
        self.out, self.data, self.downscale, self.dev, self.seed = out, data, downscale, dev, seed
        self.budget, self.eval_views, self.poll_seconds, self.print_fn = budget, eval_views, poll_seconds, print_fn
        self.exe = [sys.executable]
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if nproc > 1:
            # torchrun starts a script file, not a -c string: the wrapper is written beside the results.
            script = out / "train_child.py"
            atomic_write_text(script, TRAIN_WRAPPER)
            self.train_exe = self.exe + ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
                                         str(script)]
        else:
            self.train_exe = self.exe + ["-c", TRAIN_WRAPPER]

    def train(self, tag: str, name: str, rec: dict, run_dir: Path) -> bool:
        if run_dir.exists():
            shutil.rmtree(run_dir)  # the trainer appends to train_log.jsonl: start clean
        rec.update(run_dir=str(run_dir), train_log=str(run_dir / "train.log"), status="training")
        peak_file = run_dir / "train_peak.json"
        max_time, max_steps = self.budget["max_time"], self.budget["max_steps"]
        cmd = self.train_exe + [str(peak_file), "train", "--data", str(self.data), "--preset", name,
                          "--downscale", str(self.downscale), "--device", str(self.dev), "--seed", str(self.seed),
                          "--output", str(run_dir), "--overwrite"]
        if max_time is not None:
            cmd += ["--max-time", str(max_time)]
        if max_steps is not None:
            cmd += ["--max-steps", str(max_steps)]
        progress = TrainProgress(tag, run_dir, self.print_fn, max_time, max_steps)
        child = run_child(cmd, run_dir / "train.log", on_poll=progress, poll_seconds=self.poll_seconds, env=self.env)
        summary_path = run_dir / "train_summary.json"
        if child.returncode != 0 or not summary_path.is_file():
            return self._failed(tag, rec, "train", "training", child.returncode, run_dir / "train.log")
        fill_train(rec, run_dir, json.loads(summary_path.read_text()), child.seconds,
                   train_peak_memory(child, peak_file))
        self.print_fn(f"{tag}: trained {rec['steps']} steps in {rec['train_seconds']:.1f} s "
                      f"({rec['rays_per_second']:.0f} rays/s), final val PSNR {fmt(rec['final_val_psnr'], '.2f')} dB, "
                      f"peak memory {fmt(rec['train_peak_memory_mb'], '.0f')} MiB ({rec['train_peak_memory_kind']})")
        return True

    def evaluate(self, tag: str, rec: dict, run_dir: Path) -> bool:
        rec["status"] = "evaluating"
        eval_json = run_dir / "eval" / "test.json"
        cmd = self.exe + ["-m", "ppo_nerf", "eval", "--run", str(run_dir), "--data", str(self.data),
                          "--split", "test", "--device", str(self.dev), "--output", str(eval_json)]
        if self.eval_views is not None:
            cmd += ["--max-views", str(self.eval_views)]
        self.print_fn(f"{tag}: evaluating on the test split"
                      + (f" (first {self.eval_views} views)" if self.eval_views is not None else ""))
        progress = EvalProgress(tag, run_dir / "eval.log", self.print_fn)
        child = run_child(cmd, run_dir / "eval.log", on_poll=progress, poll_seconds=self.poll_seconds, env=self.env)
        if child.returncode != 0 or not eval_json.is_file():
            return self._failed(tag, rec, "eval", "evaluation", child.returncode, run_dir / "eval.log")
        fill_eval(rec, json.loads(eval_json.read_text()), eval_json, child.seconds)
        rec["status"] = "ok"
        self.print_fn(f"{tag}: test PSNR {fmt(rec['test_psnr'], '.2f')} dB, SSIM {fmt(rec['test_ssim'], '.4f')}, "
                      f"LPIPS {fmt(rec['test_lpips'], '.4f', 'n/a')}, {fmt(rec['samples_per_ray'], '.1f')} samples/ray, "
                      f"{fmt(rec['render_seconds_per_image'], '.3f')} s/image over {rec['eval_views']} views")
        return True

    def _failed(self, tag: str, rec: dict, stage: str, what: str, code: int, log: Path) -> bool:
        err = last_error_line(log) or "no output"
        rec.update(status="failed", failed_stage=stage, error=f"{what} exited with code {code}: {err} (log: {log})")
        self.print_fn(f"{tag}: FAILED in {what}: {rec['error']}")
        return False


def bench(data: str | Path, presets: str | Sequence[str], output: str | Path, downscale: int = 1,
          max_time: Optional[float] = None, max_steps: Optional[int] = None, eval_views: Optional[int] = None,
          device: str = "auto", seed: int = 0, command: Optional[Sequence[str]] = None, figures: bool = True,
          poll_seconds: float = 3.0, print_fn: PrintFn = print, nproc: int = 1) -> dict:
    """Trains and evaluates ``presets`` one after another; writes OUT/results.json, results.md and
    figures; returns the results dict (a preset that failed has ``error`` set). ``nproc`` > 1 trains
    each preset data-parallel in that many processes (torchrun, one machine)."""
    from ppo_nerf.pipeline import resolve_device

    names = parse_presets(presets)
    data = Path(data)
    check_arguments(data, max_time, max_steps, eval_views, downscale)
    dev = resolve_device(device)
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise PPONeRFError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    budget = _budget(max_time, max_steps)
    argv = list(command) if command is not None else list(sys.argv)
    if nproc < 1:
        raise PPONeRFError(f"--nproc {nproc}: expected a positive number of processes")
    results = new_results(names, data, downscale, budget, eval_views, dev, device, argv)
    results["nproc"] = nproc
    write_json(out / "results.json", results)
    runner = _PresetRunner(out, data, downscale, dev, seed, budget, eval_views, poll_seconds, print_fn, nproc)
    t_start = time.perf_counter()
    budget_text = (f"{max_time:g} s" if max_time is not None else f"{max_steps} steps" if max_steps is not None
                   else "the preset's default steps")
    print_fn(f"ppo-nerf bench: {len(names)} preset{'s' if len(names) != 1 else ''} on {data} (downscale {downscale}), "
             f"{budget_text} each, device {dev}{f', {nproc} processes each' if nproc > 1 else ''} -> {out}")
    try:
        for i, (name, rec) in enumerate(zip(names, results["presets"]), 1):
            tag = f"[{i}/{len(names)}] {name}"
            run_dir = out / "runs" / name
            print_fn(f"{tag}: training ({time.perf_counter() - t_start:.0f} s since start)")
            if runner.train(tag, name, rec, run_dir):
                runner.evaluate(tag, rec, run_dir)
            write_json(out / "results.json", results)
    except KeyboardInterrupt:
        for rec in results["presets"]:
            if rec["status"] not in ("ok", "failed"):
                stage = {"pending": "not started", "training": "train", "evaluating": "eval"}.get(rec["status"])
                rec.update(status="failed", failed_stage=stage, error="interrupted")
        finish(results, out, t_start, figures=False, print_fn=print_fn, skipped="interrupted")
        raise
    finish(results, out, t_start, figures=figures, print_fn=print_fn)
    return results


def finish(results: dict, out: Path, t_start: float, figures: bool, print_fn: PrintFn,
           skipped: str = "not asked for (--no-figures)") -> None:
    """The end of a benchmark: results.json and results.md, then the figures, then both again."""
    results["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    results["wall_seconds"] = time.perf_counter() - t_start
    # The numbers first, so a figure that cannot be drawn never costs them.
    write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", results_markdown(results))
    if figures:
        made, skipped = _figures(results, out / "figures")
        results["figures"] = [str(p) for p in made]
        if skipped:
            print_fn(f"figures skipped: {skipped}")
    results["figures_skipped"] = skipped
    write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", results_markdown(results))
    print_fn("")
    print_fn(summary_table(results))
    print_fn(f"\nwrote {out / 'results.json'}, {out / 'results.md'}"
             + (f" and {len(results['figures'])} figures in {out / 'figures'}" if results["figures"] else ""))


def _figures(results: dict, fig_dir: Path) -> tuple[list, Optional[str]]:
    """The figures, or none and why: matplotlib is an optional extra, and a figure bug must not lose
    the benchmark."""
    try:
        from ppo_nerf.bench.figures import make_figures

        return make_figures(results, fig_dir)
    except ImportError as e:
        return [], f"matplotlib is not installed ({e}); pip install -e '.[figures]'"
    except Exception as e:
        return [], f"figure generation failed: {type(e).__name__}: {e}"
