"""The shape of ``results.json``: its keys, the validation-PSNR levels, the paper's numbers, and the
labels and units every part of the benchmark prints. The leaf that the runner, the report and the
figures all import, so none of them imports another."""

from __future__ import annotations

from typing import Optional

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
"""The paper's rows of Tables 2 and 3, printed beside ours."""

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

REQUIRED_WITHOUT_ERROR = ("steps", "train_seconds", "rays_per_second", "train_peak_memory_mb",
                          "train_peak_memory_kind", "test_psnr", "test_ssim", "samples_per_ray",
                          "render_seconds_per_image", "eval_peak_memory_mb", "eval_views")
"""Keys a preset that did not fail must have a value for."""

MEMORY_KINDS = {"cuda_max_allocated": "CUDA max allocated", "cpu_rss": "peak RSS"}
"""What a peak-memory number measures: its ``*_memory_kind`` value -> the words tables and figures print."""


def memory_kind(device: str) -> str:
    """The memory kind a process on ``device`` reports (CUDA max allocated on a GPU, peak RSS on a CPU)."""
    return "cuda_max_allocated" if str(device).startswith("cuda") else "cpu_rss"


def memory_kind_text(kind: Optional[str]) -> str:
    return MEMORY_KINDS.get(kind or "", kind or "-")


def time_unit(seconds: float) -> tuple[float, str]:
    """The unit that reads best for a duration: (seconds per unit, name) for s, min or h."""
    if seconds >= 2 * 3600:
        return 3600.0, "hours"
    if seconds >= 120:
        return 60.0, "minutes"
    return 1.0, "seconds"


def fmt_duration(seconds: Optional[float]) -> str:
    """``95.0 s``, ``12.5 min`` or ``3.10 h``; ``-`` for None."""
    if seconds is None:
        return "-"
    scale, unit = time_unit(seconds)
    if unit == "seconds":
        return f"{seconds:.1f} s"
    if unit == "minutes":
        return f"{seconds / scale:.1f} min"
    return f"{seconds / scale:.2f} h"


def fmt(v, spec: str, none: str = "-") -> str:
    """``format(v, spec)``, or ``none`` for a missing value."""
    return none if v is None else format(v, spec)


def empty_record(preset: str) -> dict:
    """A preset's record before anything ran: every key present, the numbers null."""
    rec = {k: None for k in PRESET_FIELDS}
    rec.update(preset=preset, status="pending", time_to_psnr={str(level): None for level in PSNR_LEVELS},
               val_curve=[], per_image=[])
    return rec


def check_results(results: dict) -> list[str]:
    """What a results dict lacks against the schema (empty when complete): the top-level keys, and
    each preset's keys; a preset without an error must have its numbers."""
    problems = [f"missing {k}" for k in TOP_LEVEL_FIELDS if k not in results]
    for i, rec in enumerate(results.get("presets") or []):
        name = rec.get("preset", f"#{i}")
        problems += [f"{name}: missing {k}" for k in PRESET_FIELDS if k not in rec]
        if rec.get("error") is None:
            problems += [f"{name}: {k} is null without an error" for k in REQUIRED_WITHOUT_ERROR if rec.get(k) is None]
            if rec.get("test_lpips") is None and not rec.get("lpips_unavailable_reason"):
                problems.append(f"{name}: test_lpips is null without lpips_unavailable_reason")
        if set((rec.get("time_to_psnr") or {})) != {str(level) for level in PSNR_LEVELS}:
            problems.append(f"{name}: time_to_psnr must have the levels {', '.join(map(str, PSNR_LEVELS))}")
    if not results.get("presets"):
        problems.append("no presets")
    return problems
