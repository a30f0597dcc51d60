"""Filling a preset's record from what its children wrote: the training log (read while it is
still being written), the training summary and the eval JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

from ppo_nerf.bench.schema import PSNR_LEVELS, memory_kind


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


def fill_train(rec: dict, run_dir: Path, summary: dict, wall: float, peak: dict) -> None:
    """The training columns: the summary, the validation curve from the log, and the peak memory."""
    log = read_jsonl(run_dir / "train_log.jsonl")
    curve = val_curve(log, summary)
    rec.update(steps=summary.get("steps"), train_seconds=summary.get("train_seconds"), train_wall_seconds=wall,
               rays_per_second=summary.get("rays_per_second"), final_val_psnr=summary.get("final_val_psnr"),
               world_size=summary.get("world_size", 1),
               val_curve=curve, time_to_psnr=time_to_psnr(curve))
    rec.update(peak)


def fill_eval(rec: dict, report: dict, eval_json: Path, seconds: float) -> None:
    """The test-split columns from an eval JSON."""
    r = report.get("results", {})
    rec.update(eval_json=str(eval_json), images_dir=str(eval_json.parent / f"{eval_json.stem}_images"),
               test_psnr=r.get("psnr"), test_ssim=r.get("ssim"), test_lpips=r.get("lpips"),
               lpips_unavailable_reason=r.get("lpips_unavailable_reason"), samples_per_ray=r.get("samples_per_ray"),
               render_seconds_per_image=r.get("render_seconds_per_image"), eval_peak_memory_mb=r.get("peak_memory_mb"),
               eval_peak_memory_kind=memory_kind(str(report.get("device", "cpu"))),
               eval_views=r.get("n_views"), eval_views_in_split=r.get("n_views_in_split"), eval_seconds=seconds,
               per_image=report.get("per_image", []), background=report.get("background"))
