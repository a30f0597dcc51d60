"""The benchmark's tables: the summary printed at the end and results.md, with Table 2 (training
time, rendering time, memory) and Table 3 (PSNR, SSIM, LPIPS) in the paper's shape beside the
paper's own rows."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from ppo_nerf.bench.schema import PSNR_LEVELS, fmt, fmt_duration, memory_kind_text


def _change(v: Optional[float], ref: Optional[float]) -> str:
    if v is None or ref is None or ref == 0:
        return "-"
    return f"{(v - ref) / ref * 100:+.1f}%"


def summary_table(results: dict) -> str:
    """The short table printed at the end."""
    lines = [f"{'preset':<15} {'steps':>7} {'train':>10} {'PSNR':>7} {'SSIM':>7} {'LPIPS':>7} {'spr':>6} "
             f"{'s/img':>7} {'mem MiB':>8}  status"]
    for r in results["presets"]:
        lines.append(f"{r['preset']:<15} {fmt(r['steps'], 'd'):>7} {fmt_duration(r['train_seconds']):>10} "
                     f"{fmt(r['test_psnr'], '.2f'):>7} {fmt(r['test_ssim'], '.4f'):>7} {fmt(r['test_lpips'], '.4f'):>7} "
                     f"{fmt(r['samples_per_ray'], '.1f'):>6} {fmt(r['render_seconds_per_image'], '.3f'):>7} "
                     f"{fmt(r['train_peak_memory_mb'], '.0f'):>8}  {r['status'] if not r.get('error') else 'FAILED: ' + r['error'][:80]}")
    return "\n".join(lines)


def results_markdown(results: dict) -> str:
    """results.md: Tables 2 and 3 in the paper's shape, ours beside the paper's, and the run's facts."""
    recs = results["presets"]
    ref_name = results.get("reference_preset")
    ref = next((r for r in recs if r["preset"] == ref_name), None)
    out = _facts(results, recs)
    out += _table2(recs, ref, ref_name, results["paper"])
    out += _table3(recs, results["paper"])
    out += _convergence(results, recs)
    return "\n".join(out) + "\n"


def _facts(results: dict, recs: list[dict]) -> list[str]:
    """The opening lines: presets, data, budget, device, test views, machine, commit and command."""
    m, d, b = results["machine"], results["device"], results["budget"]
    budget = (f"{b['max_time']:g} s of training" if b.get("max_time") is not None else
              f"{b['max_steps']} steps" if b.get("max_steps") is not None else "each preset's default steps")
    if (results.get("nproc") or 1) > 1:
        budget += f" in {results['nproc']} data-parallel processes (torchrun)"
    git = results.get("git_commit") or {}
    pages = m.get("huge_pages") or {}  # allocator.py; absent from results written before it
    huge = "" if not pages else f", huge pages {'on' if pages.get('in_use') else 'off'}"
    dev_text = d.get("cuda_device") or m.get("cpu_model") or m.get("processor")
    views = sorted({r["eval_views"] for r in recs if r.get("eval_views") is not None})
    split_views = sorted({r["eval_views_in_split"] for r in recs if r.get("eval_views_in_split") is not None})
    return ["# ppo-nerf bench", "",
            f"{len(recs)} preset{'s' if len(recs) != 1 else ''} on `{results['data']}` (downscale {results['downscale']}), {budget} each, "
            f"device `{d['resolved']}` ({dev_text}); test metrics over "
            f"{', '.join(map(str, views)) or '-'} of {', '.join(map(str, split_views)) or '-'} test views.",
            "",
            f"Machine: {m['platform']}, {m.get('cpu_count')} CPUs, torch {results['torch']} "
            f"({m.get('torch_threads')} threads{huge}); commit {git.get('commit', 'unknown')}"
            + (" (with uncommitted changes)" if git.get("dirty") else "") + ".",
            "", "Command:", "", "```", results["command"], "```", ""]


def _table2(recs: list[dict], ref: Optional[dict], ref_name: Optional[str], p: dict) -> list[str]:
    """Table 2: training time, rendering time and memory, changes against ``ref``, the paper's rows."""
    kinds = sorted({memory_kind_text(r.get("train_peak_memory_kind")) for r in recs if r.get("train_peak_memory_kind")})
    out = ["## Table 2: training time, rendering time, memory", "",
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
            f"{fmt(r['render_seconds_per_image'], '.3f')} | "
            f"{'-' if r is ref else _change(r['render_seconds_per_image'], rr and rr['render_seconds_per_image'])} | "
            f"{fmt(r['train_peak_memory_mb'], ',.0f')} | "
            f"{'-' if r is ref else _change(r['train_peak_memory_mb'], rr and rr['train_peak_memory_mb'])} | "
            f"{fmt(r['eval_peak_memory_mb'], ',.0f')} |")
    pn, pp, pc = p["nerf"], p["ppo-nerf"], p["change_percent"]
    out += [f"| {pn['label']} | {pn['train_hours']} h | - | {pn['render_seconds']} | - | {pn['vram_mib']:,} | - | |",
            f"| {pp['label']} | {pp['train_hours']} h | {pc['train']:+.1f}% | {pp['render_seconds']} | "
            f"{pc['render']:+.1f}% | {pp['vram_mib']:,} | {pc['vram']:+.1f}% | |",
            "", f"Paper rows: {p['source']}; its memory is GPU VRAM.", ""]
    return out


def _table3(recs: list[dict], p: dict) -> list[str]:
    """Table 3: PSNR, SSIM, LPIPS and samples per ray, the paper's rows, why LPIPS is missing."""
    pn, pp = p["nerf"], p["ppo-nerf"]
    out = ["## Table 3: rendering quality on the test split", "",
           "| method | PSNR (dB) | SSIM | LPIPS | samples/ray |", "|---|---|---|---|---|"]
    reasons = set()
    for r in recs:
        if r.get("test_psnr") is None:
            out.append(f"| {r['preset']} | failed: {(r.get('error') or '-')[:60]} | | | |")
            continue
        if r.get("test_lpips") is None and r.get("lpips_unavailable_reason"):
            reasons.add(r["lpips_unavailable_reason"])
        out.append(f"| {r['preset']} | {fmt(r['test_psnr'], '.2f')} | {fmt(r['test_ssim'], '.4f')} | "
                   f"{fmt(r['test_lpips'], '.4f', 'n/a')} | {fmt(r['samples_per_ray'], '.1f')} |")
    out += [f"| {pn['label']} | {pn['psnr']:.2f} | {pn['ssim']:.4f} | {pn['lpips']:.4f} | - |",
            f"| {pp['label']} | {pp['psnr']:.2f} | {pp['ssim']:.4f} | {pp['lpips']:.4f} | - |", ""]
    if reasons:
        out += ["LPIPS n/a: " + "; ".join(sorted(reasons)), ""]
    return out


def _convergence(results: dict, recs: list[dict]) -> list[str]:
    """Seconds to each PSNR level, throughput, failures and figures."""
    out = ["## Convergence and throughput", "",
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
        out.append(f"| {r['preset']} | {r['steps']} | {fmt(r['rays_per_second'], ',.0f')} | "
                   + " | ".join(fmt_duration(tt.get(str(lv))) for lv in PSNR_LEVELS)
                   + f" | {fmt(r['final_val_psnr'], '.2f')} | {fmt(r['train_wall_seconds'], '.1f')} |")
    errors = [r for r in recs if r.get("error")]
    if errors:
        out += ["", "## Failures", ""] + [f"- `{r['preset']}` ({r['failed_stage']}): {r['error']}" for r in errors]
    if results.get("figures"):
        out += ["", "## Figures", ""] + [f"- `figures/{Path(f).name}`" for f in results["figures"]]
    elif results.get("figures_skipped"):
        out += ["", f"Figures skipped: {results['figures_skipped']}"]
    return out
