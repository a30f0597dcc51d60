"""`ppo-nerf bench`: train and evaluate presets side by side under one budget, then tabulate and plot.

Every preset is trained in its own process (``python -m ppo_nerf train``), one after another, so a
preset's peak memory is its own; then each run is evaluated on the test split in another process
(``python -m ppo_nerf eval``). The parent only watches: it polls the child's ``train_log.jsonl``
for progress, reads the child's peak resident set size from ``wait4`` and collects the JSON files
the children write. It writes

    OUT/results.json       every number, with the machine, device, torch, git commit and command
    OUT/results.md         Table 2 (training time, rendering time, memory) and Table 3 (PSNR,
                           SSIM, LPIPS) in the paper's shape, the paper's numbers beside ours
    OUT/figures/*.png      Figures 4-7 of the paper, PSNR against training time, samples per pixel
    OUT/runs/PRESET/       each run folder (train.log: the child's output; eval/test.json, images)

A preset whose training or evaluation fails gets ``"error"`` in results.json; the others still
run, and the command exits non-zero at the end.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

from ppo_nerf.errors import PPONeRFError

SCHEMA_VERSION = 1
PSNR_LEVELS = (20, 25, 28, 30)
"""Validation PSNR levels (dB) whose first crossing time is recorded."""

PAPER = {
    "source": "PPO-NeRF paper, Tables 2 and 3 (one NVIDIA L40S GPU, NeRF-synthetic)",
    "nerf": {"label": "Conventional NeRF (paper)", "train_hours": 18.2, "render_seconds": 11.4, "vram_mib": 45266,
             "psnr": 30.5785, "ssim": 0.9556, "lpips": 0.0750},
    "ppo-nerf": {"label": "Proposed PPO-NeRF (paper)", "train_hours": 4.8, "render_seconds": 6.3, "vram_mib": 31714,
                 "psnr": 32.3664, "ssim": 0.9654, "lpips": 0.0668},
    "change_percent": {"train": -73.6, "render": -44.7, "vram": -29.9},
}

TOP_LEVEL_FIELDS = ("schema_version", "command", "argv", "machine", "device", "torch", "git_commit", "data",
                    "downscale", "budget", "eval_views", "started_at", "finished_at", "wall_seconds",
                    "reference_preset", "paper", "presets", "figures", "figures_skipped")
"""Keys every results.json has."""

PRESET_FIELDS = (
    "preset", "status", "error", "failed_stage", "run_dir", "train_log",
    # training
    "steps", "train_seconds", "train_wall_seconds", "rays_per_second", "final_val_psnr",
    "train_peak_memory_mb", "train_peak_memory_kind", "train_peak_rss_mb", "time_to_psnr", "val_curve",
    # test split
    "eval_json", "images_dir", "test_psnr", "test_ssim", "test_lpips", "lpips_unavailable_reason",
    "samples_per_ray", "render_seconds_per_image", "eval_peak_memory_mb", "eval_peak_memory_kind",
    "eval_views", "eval_views_in_split", "eval_seconds", "per_image",
)
"""Keys every preset record in results.json has (null where a stage failed or a value is missing)."""


# --------------------------------------------------------------------------------------------------
# Arguments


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


def _check_data(data: Path) -> None:
    """The dataset's own errors, one line, before any child starts (the train split's JSON only)."""
    from ppo_nerf.errors import DatasetError

    if not data.is_dir():
        raise DatasetError(f"{data}: dataset folder not found" if not data.exists() else f"{data}: not a folder")
    if not (data / "transforms_train.json").is_file() and not (data / "transforms.json").is_file():
        raise DatasetError(f"{data}: no transforms file (looked for transforms_train.json and transforms.json)")


# --------------------------------------------------------------------------------------------------
# Reading what the children write


def read_jsonl(path: Path) -> list[dict]:
    """The complete lines of a JSONL file that is perhaps still being written (a torn last line is skipped)."""
    records = []
    try:
        text = Path(path).read_text()
    except OSError:
        return records
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict):
            records.append(rec)
    return records


def val_curve(log: list[dict], summary: Optional[dict] = None) -> list[dict]:
    """Validation PSNR against training time: the log's ``val_psnr`` lines, plus the final
    validation of the summary (at the end of training) where it is later than the last line."""
    curve = [{"time": float(r["time"]), "step": r.get("step"), "val_psnr": float(r["val_psnr"])}
             for r in log if "val_psnr" in r and "time" in r and r["val_psnr"] is not None]
    if summary and summary.get("final_val_psnr") is not None and summary.get("train_seconds") is not None:
        t = float(summary["train_seconds"])
        if not curve or t > curve[-1]["time"]:
            curve.append({"time": t, "step": summary.get("steps"), "val_psnr": float(summary["final_val_psnr"])})
    return curve


def time_to_psnr(curve: list[dict], levels: Sequence[float] = PSNR_LEVELS) -> dict[str, Optional[float]]:
    """Training seconds at which validation PSNR first reached each level; None where never."""
    out = {}
    for level in levels:
        hit = next((p["time"] for p in curve if p["val_psnr"] >= level), None)
        out[str(level)] = hit
    return out


def empty_record(preset: str) -> dict:
    rec = {k: None for k in PRESET_FIELDS}
    rec.update(preset=preset, status="pending", time_to_psnr={str(level): None for level in PSNR_LEVELS},
               val_curve=[], per_image=[])
    return rec


def fill_train(rec: dict, run_dir: Path, summary: dict, wall: float, peak: dict) -> None:
    log = read_jsonl(run_dir / "train_log.jsonl")
    curve = val_curve(log, summary)
    rec.update(steps=summary.get("steps"), train_seconds=summary.get("train_seconds"), train_wall_seconds=wall,
               rays_per_second=summary.get("rays_per_second"), final_val_psnr=summary.get("final_val_psnr"),
               val_curve=curve, time_to_psnr=time_to_psnr(curve))
    rec.update(peak)


def fill_eval(rec: dict, report: dict, eval_json: Path, seconds: float) -> None:
    r = report.get("results", {})
    device = str(report.get("device", "cpu"))
    rec.update(eval_json=str(eval_json), images_dir=str(eval_json.parent / f"{eval_json.stem}_images"),
               test_psnr=r.get("psnr"), test_ssim=r.get("ssim"), test_lpips=r.get("lpips"),
               lpips_unavailable_reason=r.get("lpips_unavailable_reason"), samples_per_ray=r.get("samples_per_ray"),
               render_seconds_per_image=r.get("render_seconds_per_image"), eval_peak_memory_mb=r.get("peak_memory_mb"),
               eval_peak_memory_kind="cuda_max_allocated" if device.startswith("cuda") else "cpu_rss",
               eval_views=r.get("n_views"), eval_views_in_split=r.get("n_views_in_split"), eval_seconds=seconds,
               per_image=report.get("per_image", []), background=report.get("background"))


def check_results(results: dict) -> list[str]:
    """What a results dict lacks against the schema (empty when complete): the top-level keys, and
    each preset's keys; a preset without an error must have its numbers."""
    problems = [f"missing {k}" for k in TOP_LEVEL_FIELDS if k not in results]
    for i, rec in enumerate(results.get("presets") or []):
        name = rec.get("preset", f"#{i}")
        problems += [f"{name}: missing {k}" for k in PRESET_FIELDS if k not in rec]
        if rec.get("error") is None:
            for k in ("steps", "train_seconds", "rays_per_second", "train_peak_memory_mb", "train_peak_memory_kind",
                      "test_psnr", "test_ssim", "samples_per_ray", "render_seconds_per_image", "eval_peak_memory_mb",
                      "eval_views"):
                if rec.get(k) is None:
                    problems.append(f"{name}: {k} is null without an error")
            if rec.get("test_lpips") is None and not rec.get("lpips_unavailable_reason"):
                problems.append(f"{name}: test_lpips is null without lpips_unavailable_reason")
        if set((rec.get("time_to_psnr") or {})) != {str(level) for level in PSNR_LEVELS}:
            problems.append(f"{name}: time_to_psnr must have the levels {', '.join(map(str, PSNR_LEVELS))}")
    if not results.get("presets"):
        problems.append("no presets")
    return problems


# --------------------------------------------------------------------------------------------------
# Children


def _rss_mb(ru_maxrss: int) -> float:
    return ru_maxrss / 2 ** 20 if sys.platform == "darwin" else ru_maxrss / 1024  # bytes on macOS, KiB on Linux


# The training child: `ppo_nerf.cli.main(argv)` in a process of its own, then its own peaks to a JSON
# file. CUDA max allocated can only be read inside the process that allocated.
_TRAIN_WRAPPER = r"""
import json, resource, sys
from ppo_nerf.cli import main
report, argv = sys.argv[1], sys.argv[2:]
code = main(argv)
peak = {"ru_maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "cuda_max_allocated_mb": None}
torch = sys.modules.get("torch")
if torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized():
    peak["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
with open(report, "w") as f:
    json.dump(peak, f)
raise SystemExit(code)
"""


class ChildResult:
    def __init__(self, returncode: int, seconds: float, max_rss_mb: Optional[float]):
        self.returncode, self.seconds, self.max_rss_mb = returncode, seconds, max_rss_mb


def _last_error_line(log_path: Path) -> Optional[str]:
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
                        max_rss = _rss_mb(usage.ru_maxrss)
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
            # Interrupted. A Ctrl-C in the terminal reached the child too, and a trainer saves its last
            # step on SIGINT: give it time to do so, then ask once more, then kill it.
            for action, wait in ((None, 10), (signal.SIGINT, 60), (signal.SIGKILL, None)):
                if proc.poll() is not None:
                    break
                if action is not None:
                    proc.send_signal(action)
                try:
                    proc.wait(timeout=wait)
                except subprocess.TimeoutExpired:
                    pass
            raise
    return ChildResult(proc.returncode, time.perf_counter() - t0, max_rss)


# --------------------------------------------------------------------------------------------------
# Metadata


def git_commit(root: Optional[Path] = None) -> Optional[dict]:
    """The project's git commit (and whether tracked files differ from it), or None outside a checkout."""
    root = Path(root) if root else Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return {"commit": sha.stdout.strip(), "dirty": bool(dirty.stdout.strip()) if dirty.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict:
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    try:
        with open("/proc/cpuinfo") as f:
            model = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), None)
        if model:
            info["cpu_model"] = model
    except OSError:
        pass
    return info


def device_info(device) -> dict:
    import torch

    info = {"requested": None, "resolved": str(device), "cuda_available": torch.cuda.is_available()}
    if device.type == "cuda":
        info["cuda_device"] = torch.cuda.get_device_name(device)
        info["cuda_version"] = torch.version.cuda
    return info


# --------------------------------------------------------------------------------------------------
# The benchmark


def _fmt(v, spec: str, none: str = "-") -> str:
    return none if v is None else format(v, spec)


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def bench(data: str | Path, presets: str | Sequence[str], output: str | Path, downscale: int = 1,
          max_time: Optional[float] = None, max_steps: Optional[int] = None, eval_views: Optional[int] = None,
          device: str = "auto", seed: int = 0, command: Optional[Sequence[str]] = None, figures: bool = True,
          poll_seconds: float = 3.0, print_fn: Callable[[str], None] = print) -> dict:
    """Trains and evaluates ``presets`` one after another; writes OUT/results.json, results.md and
    figures; returns the results dict (a preset that failed has ``error`` set)."""
    from ppo_nerf.pipeline import resolve_device

    names = parse_presets(presets)
    if max_time is not None and max_steps is not None:
        raise PPONeRFError("give --max-time or --max-steps, not both")
    if max_time is not None and not max_time > 0:
        raise PPONeRFError(f"--max-time must be positive, got {max_time}")
    for flag, v in (("--max-steps", max_steps), ("--eval-views", eval_views), ("--downscale", downscale)):
        if v is not None and (not isinstance(v, int) or v < 1):
            raise PPONeRFError(f"{flag} must be a positive integer, got {v!r}")
    data = Path(data)
    _check_data(data)
    dev = resolve_device(device)
    import torch

    out = Path(output)
    if out.exists() and not out.is_dir():
        raise PPONeRFError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    argv = list(command) if command is not None else list(sys.argv)
    budget = {"max_time": max_time, "max_steps": max_steps,
              "kind": "time" if max_time is not None else "steps" if max_steps is not None else "preset default"}
    results = {
        "schema_version": SCHEMA_VERSION, "command": " ".join(argv), "argv": argv, "machine": machine_info(),
        "device": {**device_info(dev), "requested": device}, "torch": torch.__version__, "git_commit": git_commit(),
        "data": str(data), "downscale": downscale, "budget": budget, "eval_views": eval_views,
        "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"), "finished_at": None,
        "wall_seconds": None, "reference_preset": "nerf" if "nerf" in names else names[0], "paper": PAPER,
        "presets": [empty_record(n) for n in names], "figures": [], "figures_skipped": None,
    }
    write_json(out / "results.json", results)
    exe = [sys.executable]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t_start = time.perf_counter()
    budget_text = (f"{max_time:g} s" if max_time is not None else f"{max_steps} steps" if max_steps is not None
                   else "the preset's default steps")
    print_fn(f"ppo-nerf bench: {len(names)} preset{'s' if len(names) != 1 else ''} on {data} (downscale {downscale}), {budget_text} each, "
             f"device {dev} -> {out}")

    try:
        for i, (name, rec) in enumerate(zip(names, results["presets"]), 1):
            tag = f"[{i}/{len(names)}] {name}"
            run_dir = out / "runs" / name
            if run_dir.exists():
                shutil.rmtree(run_dir)  # the trainer appends to train_log.jsonl: start clean
            rec.update(run_dir=str(run_dir), train_log=str(run_dir / "train.log"), status="training")
            peak_file = run_dir / "train_peak.json"
            cmd = exe + ["-c", _TRAIN_WRAPPER, str(peak_file), "train", "--data", str(data), "--preset", name,
                         "--downscale", str(downscale), "--device", str(dev), "--seed", str(seed),
                         "--output", str(run_dir), "--overwrite"]
            if max_time is not None:
                cmd += ["--max-time", str(max_time)]
            if max_steps is not None:
                cmd += ["--max-steps", str(max_steps)]
            print_fn(f"{tag}: training ({time.perf_counter() - t_start:.0f} s since start)")
            seen = {"val": None, "printed": -1e9}
            goal = f"/{max_time:g} s" if max_time is not None else ""
            step_goal = f"/{max_steps}" if max_steps is not None else ""

            def progress(elapsed: float, tag=tag, run_dir=run_dir, seen=seen, goal=goal, step_goal=step_goal) -> None:
                # One line per new validation PSNR in the child's log, else a heartbeat every 30 s.
                log = read_jsonl(run_dir / "train_log.jsonl")
                steps = [r for r in log if "step" in r and "loss" in r]
                vals = [r for r in log if "val_psnr" in r]
                val_key = vals[-1]["step"] if vals else None
                if val_key == seen["val"] and elapsed - seen["printed"] < 30:
                    return
                seen.update(val=val_key, printed=elapsed)
                stxt = (f"step {steps[-1]['step']}{step_goal}, train PSNR {steps[-1]['psnr']:.2f} dB" if steps
                        else "starting")
                vtxt = (f"val PSNR {vals[-1]['val_psnr']:.2f} dB at {vals[-1]['time']:.0f} s" if vals
                        else "no validation yet")
                print_fn(f"{tag}: {elapsed:.0f}{goal} s elapsed, {stxt}, {vtxt}")

            child = run_child(cmd, run_dir / "train.log", on_poll=progress, poll_seconds=poll_seconds, env=env)
            summary_path = run_dir / "train_summary.json"
            if child.returncode != 0 or not summary_path.is_file():
                err = _last_error_line(run_dir / "train.log") or "no output"
                rec.update(status="failed", failed_stage="train",
                           error=f"training exited with code {child.returncode}: {err} (log: {run_dir / 'train.log'})")
                print_fn(f"{tag}: FAILED in training: {rec['error']}")
                write_json(out / "results.json", results)
                continue
            summary = json.loads(summary_path.read_text())
            try:
                child_peak = json.loads(peak_file.read_text())
            except (OSError, json.JSONDecodeError):
                child_peak = {}
            rss = child.max_rss_mb
            if rss is None and child_peak.get("ru_maxrss") is not None:
                rss = _rss_mb(child_peak["ru_maxrss"])
            cuda_peak = child_peak.get("cuda_max_allocated_mb")
            peak = {"train_peak_rss_mb": rss,
                    "train_peak_memory_mb": cuda_peak if cuda_peak is not None else rss,
                    "train_peak_memory_kind": "cuda_max_allocated" if cuda_peak is not None else "cpu_rss"}
            fill_train(rec, run_dir, summary, child.seconds, peak)
            print_fn(f"{tag}: trained {rec['steps']} steps in {rec['train_seconds']:.1f} s "
                     f"({rec['rays_per_second']:.0f} rays/s), final val PSNR {_fmt(rec['final_val_psnr'], '.2f')} dB, "
                     f"peak memory {_fmt(rec['train_peak_memory_mb'], '.0f')} MiB ({rec['train_peak_memory_kind']})")

            rec["status"] = "evaluating"
            eval_json = run_dir / "eval" / "test.json"
            cmd = exe + ["-m", "ppo_nerf", "eval", "--run", str(run_dir), "--data", str(data), "--split", "test",
                         "--device", str(dev), "--output", str(eval_json)]
            if eval_views is not None:
                cmd += ["--max-views", str(eval_views)]
            print_fn(f"{tag}: evaluating on the test split"
                     + (f" (first {eval_views} views)" if eval_views is not None else ""))
            eval_seen = {"printed": 0.0}

            def eval_progress(elapsed: float, tag=tag, run_dir=run_dir, seen=eval_seen) -> None:
                if elapsed - seen["printed"] < 30:
                    return
                seen["printed"] = elapsed
                try:
                    done = sum(1 for l in (run_dir / "eval.log").read_text(errors="replace").splitlines()
                               if l.startswith("  ") and ": PSNR " in l)
                except OSError:
                    done = 0
                print_fn(f"{tag}: evaluating, {elapsed:.0f} s elapsed, {done} views rendered")

            child = run_child(cmd, run_dir / "eval.log", on_poll=eval_progress, poll_seconds=poll_seconds, env=env)
            if child.returncode != 0 or not eval_json.is_file():
                err = _last_error_line(run_dir / "eval.log") or "no output"
                rec.update(status="failed", failed_stage="eval",
                           error=f"evaluation exited with code {child.returncode}: {err} (log: {run_dir / 'eval.log'})")
                print_fn(f"{tag}: FAILED in evaluation: {rec['error']}")
                write_json(out / "results.json", results)
                continue
            fill_eval(rec, json.loads(eval_json.read_text()), eval_json, child.seconds)
            rec["status"] = "ok"
            print_fn(f"{tag}: test PSNR {_fmt(rec['test_psnr'], '.2f')} dB, SSIM {_fmt(rec['test_ssim'], '.4f')}, "
                     f"LPIPS {_fmt(rec['test_lpips'], '.4f', 'n/a')}, {_fmt(rec['samples_per_ray'], '.1f')} samples/ray, "
                     f"{_fmt(rec['render_seconds_per_image'], '.3f')} s/image over {rec['eval_views']} views")
            write_json(out / "results.json", results)
    except KeyboardInterrupt:
        for rec in results["presets"]:
            if rec["status"] not in ("ok", "failed"):
                stage = {"pending": "not started", "training": "train", "evaluating": "eval"}.get(rec["status"])
                rec.update(status="failed", failed_stage=stage, error="interrupted")
        _finish(results, out, t_start, figures=False, print_fn=print_fn, skipped="interrupted")
        raise
    _finish(results, out, t_start, figures=figures, print_fn=print_fn)
    return results


def _finish(results: dict, out: Path, t_start: float, figures: bool, print_fn: Callable[[str], None],
            skipped: str = "not asked for (--no-figures)") -> None:
    results["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    results["wall_seconds"] = time.perf_counter() - t_start
    # The numbers first, so a figure that cannot be drawn never costs them.
    write_json(out / "results.json", results)
    (out / "results.md").write_text(results_markdown(results))
    if figures:
        from ppo_nerf.bench_figures import make_figures

        try:
            made, skipped = make_figures(results, out / "figures")
        except ImportError as e:
            made, skipped = [], f"matplotlib is not installed ({e}); pip install -e '.[figures]'"
        except Exception as e:  # a figure bug must not lose the benchmark
            made, skipped = [], f"figure generation failed: {type(e).__name__}: {e}"
        results["figures"] = [str(p) for p in made]
        results["figures_skipped"] = skipped
        if skipped:
            print_fn(f"figures skipped: {skipped}")
    else:
        results["figures_skipped"] = skipped
    write_json(out / "results.json", results)
    md = results_markdown(results)
    (out / "results.md").write_text(md)
    print_fn("")
    print_fn(summary_table(results))
    print_fn(f"\nwrote {out / 'results.json'}, {out / 'results.md'}"
             + (f" and {len(results['figures'])} figures in {out / 'figures'}" if results["figures"] else ""))


# --------------------------------------------------------------------------------------------------
# Tables


def fmt_duration(seconds: Optional[float]) -> str:
    if seconds is None:
        return "-"
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


def _change(v: Optional[float], ref: Optional[float]) -> str:
    if v is None or ref is None or ref == 0:
        return "-"
    return f"{(v - ref) / ref * 100:+.1f}%"


def _memory_kind_text(kind: Optional[str]) -> str:
    return {"cuda_max_allocated": "CUDA max allocated", "cpu_rss": "peak RSS"}.get(kind or "", kind or "-")


def summary_table(results: dict) -> str:
    """The short table printed at the end."""
    lines = [f"{'preset':<15} {'steps':>7} {'train':>10} {'PSNR':>7} {'SSIM':>7} {'LPIPS':>7} {'spr':>6} "
             f"{'s/img':>7} {'mem MiB':>8}  status"]
    for r in results["presets"]:
        lines.append(f"{r['preset']:<15} {_fmt(r['steps'], 'd'):>7} {fmt_duration(r['train_seconds']):>10} "
                     f"{_fmt(r['test_psnr'], '.2f'):>7} {_fmt(r['test_ssim'], '.4f'):>7} {_fmt(r['test_lpips'], '.4f'):>7} "
                     f"{_fmt(r['samples_per_ray'], '.1f'):>6} {_fmt(r['render_seconds_per_image'], '.3f'):>7} "
                     f"{_fmt(r['train_peak_memory_mb'], '.0f'):>8}  {r['status'] if not r.get('error') else 'FAILED: ' + r['error'][:80]}")
    return "\n".join(lines)


def results_markdown(results: dict) -> str:
    """results.md: Tables 2 and 3 in the paper's shape, ours beside the paper's, and the run's facts."""
    recs = results["presets"]
    ref_name = results.get("reference_preset")
    ref = next((r for r in recs if r["preset"] == ref_name), None)
    m, d, b = results["machine"], results["device"], results["budget"]
    budget = (f"{b['max_time']:g} s of training" if b.get("max_time") is not None else
              f"{b['max_steps']} steps" if b.get("max_steps") is not None else "each preset's default steps")
    git = results.get("git_commit") or {}
    dev_text = d.get("cuda_device") or m.get("cpu_model") or m.get("processor")
    views = sorted({r["eval_views"] for r in recs if r.get("eval_views") is not None})
    split_views = sorted({r["eval_views_in_split"] for r in recs if r.get("eval_views_in_split") is not None})
    kinds = sorted({_memory_kind_text(r.get("train_peak_memory_kind")) for r in recs if r.get("train_peak_memory_kind")})
    out = ["# ppo-nerf bench", "",
           f"{len(recs)} preset{'s' if len(recs) != 1 else ''} on `{results['data']}` (downscale {results['downscale']}), {budget} each, "
           f"device `{d['resolved']}` ({dev_text}); test metrics over "
           f"{', '.join(map(str, views)) or '-'} of {', '.join(map(str, split_views)) or '-'} test views.",
           "",
           f"Machine: {m['platform']}, {m.get('cpu_count')} CPUs, torch {results['torch']} "
           f"({m.get('torch_threads')} threads); commit {git.get('commit', 'unknown')}"
           + (" (with uncommitted changes)" if git.get("dirty") else "") + ".",
           "", "Command:", "", "```", results["command"], "```", ""]

    out += ["## Table 2: training time, rendering time, memory", "",
            f"Changes are against `{ref_name}`. Training time is the trainer's own clock (data loading "
            f"excluded); rendering is the median seconds per test image; memory is the training process's peak "
            f"({', '.join(kinds) or '-'}); the evaluation process's peak is beside it.", "",
            "| method | training | change | rendering (s/image) | change | memory (MiB) | change | eval memory (MiB) |",
            "|---|---|---|---|---|---|---|---|"]
    for r in recs:
        if r.get("error") and r.get("train_seconds") is None:
            out.append(f"| {r['preset']} | failed: {r['error'][:60]} | | | | | | |")
            continue
        rr = ref if ref is not None and ref.get("error") is None else None
        out.append(
            f"| {r['preset']} | {fmt_duration(r['train_seconds'])} | "
            f"{'-' if r is ref else _change(r['train_seconds'], rr and rr['train_seconds'])} | "
            f"{_fmt(r['render_seconds_per_image'], '.3f')} | "
            f"{'-' if r is ref else _change(r['render_seconds_per_image'], rr and rr['render_seconds_per_image'])} | "
            f"{_fmt(r['train_peak_memory_mb'], ',.0f')} | "
            f"{'-' if r is ref else _change(r['train_peak_memory_mb'], rr and rr['train_peak_memory_mb'])} | "
            f"{_fmt(r['eval_peak_memory_mb'], ',.0f')} |")
    p = results["paper"]
    pn, pp, pc = p["nerf"], p["ppo-nerf"], p["change_percent"]
    out += [f"| {pn['label']} | {pn['train_hours']} h | - | {pn['render_seconds']} | - | {pn['vram_mib']:,} | - | |",
            f"| {pp['label']} | {pp['train_hours']} h | {pc['train']:+.1f}% | {pp['render_seconds']} | "
            f"{pc['render']:+.1f}% | {pp['vram_mib']:,} | {pc['vram']:+.1f}% | |",
            "", f"Paper rows: {p['source']}; its memory is GPU VRAM.", ""]

    out += ["## Table 3: rendering quality on the test split", "",
            "| method | PSNR (dB) | SSIM | LPIPS | samples/ray |", "|---|---|---|---|---|"]
    reasons = set()
    for r in recs:
        if r.get("test_psnr") is None:
            out.append(f"| {r['preset']} | failed: {(r.get('error') or '-')[:60]} | | | |")
            continue
        if r.get("test_lpips") is None and r.get("lpips_unavailable_reason"):
            reasons.add(r["lpips_unavailable_reason"])
        out.append(f"| {r['preset']} | {_fmt(r['test_psnr'], '.2f')} | {_fmt(r['test_ssim'], '.4f')} | "
                   f"{_fmt(r['test_lpips'], '.4f', 'n/a')} | {_fmt(r['samples_per_ray'], '.1f')} |")
    out += [f"| {pn['label']} | {pn['psnr']:.2f} | {pn['ssim']:.4f} | {pn['lpips']:.4f} | - |",
            f"| {pp['label']} | {pp['psnr']:.2f} | {pp['ssim']:.4f} | {pp['lpips']:.4f} | - |", ""]
    if reasons:
        out += ["LPIPS n/a: " + "; ".join(sorted(reasons)), ""]

    out += ["## Convergence and throughput", "",
            "Seconds of training until the validation PSNR (fixed 4096 validation pixels) first reached each "
            "level; `-` where it did not within the budget.", "",
            "| method | steps | train rays/s | " + " | ".join(f"to {lv} dB" for lv in PSNR_LEVELS)
            + " | final val PSNR | wall (s, with start-up) |",
            "|---|---|---|" + "---|" * len(PSNR_LEVELS) + "---|---|"]
    for r in recs:
        if r.get("train_seconds") is None:
            out.append(f"| {r['preset']} | failed |" + " |" * (len(PSNR_LEVELS) + 3))
            continue
        tt = r.get("time_to_psnr") or {}
        out.append(f"| {r['preset']} | {r['steps']} | {_fmt(r['rays_per_second'], ',.0f')} | "
                   + " | ".join(fmt_duration(tt.get(str(lv))) for lv in PSNR_LEVELS)
                   + f" | {_fmt(r['final_val_psnr'], '.2f')} | {_fmt(r['train_wall_seconds'], '.1f')} |")
    errors = [r for r in recs if r.get("error")]
    if errors:
        out += ["", "## Failures", ""] + [f"- `{r['preset']}` ({r['failed_stage']}): {r['error']}" for r in errors]
    if results.get("figures"):
        out += ["", "## Figures", ""] + [f"- `figures/{Path(f).name}`" for f in results["figures"]]
    elif results.get("figures_skipped"):
        out += ["", f"Figures skipped: {results['figures_skipped']}"]
    return "\n".join(out) + "\n"
