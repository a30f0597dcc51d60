"""summary.json of benchmarks/gpu_smoke.sh: each step's status and time, and the numbers its steps wrote.

Reads WORK/steps.tsv (name, exit status, milliseconds per step), the runs' train_summary.json,
the eval JSONs and parity verdicts, RESULTS/syncs.json, the last line of
RESULTS/field_throughput.txt and RESULTS/gpu.txt; writes RESULTS/summary.json. Exit 1 where any
step failed (a skipped one is not a failure), so the script's exit status says whether all ran.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _steps(status: Path) -> list[dict]:
    out = []
    for line in status.read_text().splitlines() if status.is_file() else []:
        name, rc, ms = (line.split("\t") + ["", ""])[:3]
        out.append({"name": name, "status": "skipped" if rc == "skipped" else ("ok" if rc == "0" else f"exit {rc}"),
                    "seconds": int(ms) / 1000 if ms.isdigit() else None})
    return out


def _runs(runs: Path) -> dict:
    keys = ("steps", "train_seconds", "steps_per_second", "rays_per_second", "precision", "final_val_psnr",
            "final_val_samples_per_ray", "device", "world_size", "stopped_by")
    out = {}
    for summary in sorted(runs.glob("*/train_summary.json")):
        s, cfg = _json(summary) or {}, _json(summary.parent / "config.json") or {}
        t = cfg.get("train", {})
        out[summary.parent.name] = {**{k: s.get(k) for k in keys},
                                    "target_samples_per_step": t.get("target_samples_per_step"),
                                    "max_rays": t.get("max_rays"), "render_chunk": t.get("render_chunk"),
                                    "sessions": len(cfg.get("sessions", []))}
    return out


def _evals(evals: Path) -> dict:
    out = {}
    for path in sorted(evals.glob("*.json")):
        data = _json(path) or {}
        if path.stem.endswith("_parity"):
            out[path.stem] = {k: data.get(k) for k in ("psnr_a", "psnr_b", "diff_db", "tol_db", "ok")}
        else:
            r = data.get("results", {})
            out[path.stem] = {k: r.get(k) for k in ("psnr", "ssim", "samples_per_ray", "render_seconds_per_image")}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    for name in ("--work", "--results", "--device", "--data"):
        ap.add_argument(name, required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--downscale", type=int, required=True)
    ap.add_argument("--procedural", action="store_true", help="the data is the procedural scene (no lego found)")
    args = ap.parse_args(argv)
    work, results = Path(args.work), Path(args.results)
    steps = _steps(work / "steps.tsv")
    ft = results / "field_throughput.txt"
    lines = [ln for ln in ft.read_text().splitlines() if ln.strip()] if ft.is_file() else []
    gpu = results / "gpu.txt"
    summary = {
        "device": args.device, "gpu": gpu.read_text().strip().splitlines() if gpu.is_file() else None,
        "data": args.data, "procedural_scene": args.procedural,
        "downscale": args.downscale, "steps": args.steps,
        "ok": all(s["status"] in ("ok", "skipped") for s in steps), "step_status": steps,
        "runs": _runs(work / "runs"), "evals": _evals(work / "evals"),
        "field_throughput": lines[-1] if lines else None, "syncs": _json(results / "syncs.json"),
    }
    (results / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    failed = [s["name"] for s in steps if s["status"] not in ("ok", "skipped")]
    print(f"gpu_smoke: {len(steps) - len(failed)} of {len(steps)} steps ok"
          + (f"; failed: {', '.join(failed)}" if failed else "") + f"; {results / 'summary.json'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
