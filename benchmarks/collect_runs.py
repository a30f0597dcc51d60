"""One result file for a study of runs that `ppo-nerf train` and `ppo-nerf eval` already made.

    python benchmarks/collect_runs.py --what "buddha, ngp-capture's regularisers" \
        --how "ppo-nerf train --data DATA --max-time 300 --seed S FLAGS --output RUN; ppo-nerf eval --run RUN --output RUN.eval.json" \
        --run "base=RUN_A:RUN_A.eval.json" --run "distortion=RUN_B:RUN_B.eval.json:--distortion-loss 0.002" \
        --placeholder DATA=data/buddha --output docs/results/STUDY.json

Each run's row holds its FLAGS (the last part of ``--run``), the settings its config.json saved
(method, seed, the depth, distortion and chroma weights, coarse to fine, the appearance codes' width,
the SH degree, the colour basis, whether the grid kept unseen cells empty, the learning rate's
final factor), its steps, rays per second, huge pages and MLP kernel (train_summary.json), its validation PSNR along the
way (train_log.jsonl) and the held-out metrics of its eval JSON, per image as well, with each
render's colourfulness against its photo's: the mean distance of a pixel's RGB from its own grey
(8-bit), render over photo, from the images eval saved beside its JSON (1: as colourful as the
photo; a field that averages colours across views renders grey, near 0).
``--placeholder NAME=PATH`` writes NAME wherever PATH appears, so no machine's folders land in the
repository.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ppo_nerf.bench.machine import machine_info


def _colourfulness(path: Path) -> float:
    import imageio.v3 as iio
    import numpy as np

    rgb = np.asarray(iio.imread(path))[..., :3].astype(np.float64)
    return float(np.abs(rgb - rgb.mean(-1, keepdims=True)).mean())


def _colour_ratio(data: Path, renders: Path, name: str):
    photos = sorted((data / "images").glob(name + ".*"))
    render = renders / f"{name}.png"
    if not photos or not render.is_file():
        return None
    return _colourfulness(render) / max(_colourfulness(photos[0]), 1e-9)


def _val_curve(run: Path) -> list:
    """[step, validation PSNR] of every validation the run's train_log.jsonl holds."""
    log = run / "train_log.jsonl"
    if not log.is_file():
        return []
    rows = (json.loads(line) for line in log.read_text().splitlines() if line.strip())
    return [[r["step"], round(r["val_psnr"], 3)] for r in rows if "val_psnr" in r]


def _row(name: str, run: Path, metrics: Path, flags: str) -> dict:
    summary = json.loads((run / "train_summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    ev = json.loads(metrics.read_text())
    r = ev["results"]
    renders = metrics.parent / f"{metrics.stem}_images"
    per_image = [{**{k: im[k] for k in ("name", "psnr", "ssim", "samples_per_ray")},
                  "colour_vs_photo": _colour_ratio(Path(config["data"]), renders, im["name"])}
                 for im in ev["per_image"]]
    ratios = [im["colour_vs_photo"] for im in per_image if im["colour_vs_photo"] is not None]
    return {
        "name": name,
        "flags": flags,
        "method": config["method"],
        "seed": config["seed"],
        "depth_loss": config["train"].get("depth_loss", 0.0),
        "distortion_loss": config["train"].get("distortion_loss", 0.0),
        "chroma_loss": config["train"].get("chroma_loss", 0.0),
        "coarse_to_fine": config["model"]["ngp"].get("coarse_to_fine", 0.0),
        "appearance_dim": config["model"]["ngp"].get("appearance_dim", 0),
        "sh_degree": config["model"]["ngp"].get("sh_degree", 4),
        "color_basis": config["model"]["ngp"].get("color_basis", "rgb"),
        "cull_unseen": config["model"]["sampler"]["occupancy"].get("cull_unseen", False),
        "lr_final_factor": config["train"].get("lr_final_factor", 0.03),
        "steps": summary.get("steps"),
        "rays_per_second": summary.get("rays_per_second"),
        "huge_pages": summary.get("huge_pages"),  # None: a run from before allocator.py
        "mlp_backend": config["model"]["ngp"].get("mlp_backend", "auto"),
        "mlp_kernel": summary.get("mlp_kernel"),  # what ran; None: a run from before the summary said it
        "psnr": r["psnr"], "ssim": r["ssim"], "samples_per_ray": r["samples_per_ray"],
        "render_seconds_per_image": r["render_seconds_per_image"],
        "colour_vs_photo": sum(ratios) / len(ratios) if ratios else None,
        "size": [r["width"], r["height"]],
        "per_image": per_image,
        "val_psnr_curve": _val_curve(run),
    }


def _scrub(text: str, placeholders: list[tuple[str, str]]) -> str:
    for name, path in sorted(placeholders, key=lambda p: -len(p[1])):  # the longest path first
        text = text.replace(path, name)
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", required=True, help="what the study compares")
    ap.add_argument("--how", required=True, help="the commands that made each run, with FLAGS for its own")
    ap.add_argument("--run", action="append", required=True, metavar="NAME=RUN:EVAL_JSON[:FLAGS]")
    ap.add_argument("--placeholder", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--output", type=Path, required=True)
    args = ap.parse_args()
    rows, places = [], []
    for spec in args.run:
        name, _, paths = spec.partition("=")
        run, metrics, flags = (paths.split(":", 2) + [""])[:3]
        rows.append(_row(name, Path(run), Path(metrics), flags))
    places = [tuple(p.split("=", 1)) for p in args.placeholder]
    out = {"what": args.what, "how": args.how, "machine": {**machine_info(), "torch": torch.__version__},
           "runs": rows}
    text = _scrub(json.dumps(out, indent=1), places)
    args.output.write_text(text + "\n")
    print(f"wrote {len(rows)} runs to {args.output}")


if __name__ == "__main__":
    main()
