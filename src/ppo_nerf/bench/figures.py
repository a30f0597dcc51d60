"""The figures of `ppo-nerf bench`, from its results dict (see :mod:`ppo_nerf.bench.run`).

    fig4_training_time.png      training time per preset (the paper's Figure 4)
    fig5_rendering_time.png     rendering seconds per test image (Figure 5)
    fig6_memory.png             peak memory of training and of evaluation (Figure 6)
    fig7_visual_comparison.png  ground truth, each preset's render and its error map on two test views (Figure 7)
    psnr_vs_time.png            validation PSNR against training time
    samples_per_pixel.png       samples per pixel of one test view for each sampler

matplotlib (the ``figures`` extra) is imported here only, with the Agg canvas and no pyplot, so
the rest of the package and the benchmark itself run without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ppo_nerf.bench.schema import PSNR_LEVELS, memory_kind_text, time_unit
from ppo_nerf.data.images import composite, to_uint8
from ppo_nerf.eval.heat_maps import ERROR_VMAX, SAMPLES_VMAX, decode_heat_map

_COLORS = {"nerf": "#7f7f7f", "ngp-uniform": "#1f77b4", "ngp-occ": "#2ca02c", "ppo-nerf": "#d62728",
           "ppo-nerf-paper": "#ff7f0e", "ppo-capture": "#9467bd", "ngp-capture": "#17becf", "ngp-prop": "#8c564b"}


def _color(name: str, i: int) -> str:
    return _COLORS.get(name, f"C{i % 10}")


def _read_png(path: Path) -> Optional[np.ndarray]:
    import imageio.v3 as iio

    try:
        return np.asarray(iio.imread(path))[..., :3]
    except Exception:  # missing or unreadable: the panel says so
        return None


def _unit(seconds: list[float]) -> tuple[float, str]:
    return time_unit(max(seconds) if seconds else 0.0)


def _bars(fig_dir: Path, fname: str, title: str, ylabel: str, names: list[str], values: list[Optional[float]],
          note: str, fmt: str, scale: float = 1.0, second: Optional[tuple[str, list[Optional[float]]]] = None,
          first_label: Optional[str] = None) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(5.0, 1.3 * len(names) + 2.5), 4.2), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(names))
    width = 0.38 if second else 0.6
    vals = [np.nan if v is None else v / scale for v in values]
    bars = ax.bar(x - (width / 2 if second else 0), vals, width, color=[_color(n, i) for i, n in enumerate(names)],
                  label=first_label)
    for b, v in zip(bars, vals):
        ax.annotate("failed" if np.isnan(v) else format(v, fmt), (b.get_x() + b.get_width() / 2, 0 if np.isnan(v) else v),
                    ha="center", va="bottom", fontsize=8, xytext=(0, 2), textcoords="offset points")
    if second:
        label2, vals2 = second
        vals2 = [np.nan if v is None else v / scale for v in vals2]
        bars2 = ax.bar(x + width / 2, vals2, width, color=[_color(n, i) for i, n in enumerate(names)], alpha=0.45,
                       hatch="//", label=label2)
        for b, v in zip(bars2, vals2):
            if not np.isnan(v):
                ax.annotate(format(v, fmt), (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=8,
                            xytext=(0, 2), textcoords="offset points")
        ax.legend(fontsize=8, loc="upper center", ncol=2)
    ax.set_xticks(x, names)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    finite = [v for v in vals + (vals2 if second else []) if not np.isnan(v)]
    ax.set_ylim(0, (max(finite) if finite else 1.0) * (1.35 if second else 1.18) or 1.0)
    ax.grid(axis="y", alpha=0.3)
    fig.text(0.01, 0.01, note, fontsize=7, color="#555555")
    fig.subplots_adjust(bottom=0.2)
    path = fig_dir / fname
    fig.savefig(path)
    return path


def _ground_truth(results: dict, names: list[str], background) -> dict[str, np.ndarray]:
    """Test-split ground truth for the named views, composited like the eval (white on synthetic scenes)."""
    import torch

    from ppo_nerf.data.dataset import load_dataset

    try:
        ds = load_dataset(results["data"], "test", int(results.get("downscale") or 1))
    except Exception:
        return {}
    bg = torch.tensor(background if background is not None else (1.0, 1.0, 1.0), dtype=torch.float32)
    index = {n: i for i, n in enumerate(ds.names)}
    out = {}
    for n in names:
        if n in index:
            out[n] = to_uint8(composite(ds.images[index[n]], bg))
    return out


def _off(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


def _visual_comparison(fig_dir: Path, results: dict, evaluated: list[dict]) -> Path:
    from matplotlib.figure import Figure

    views = [r["name"] for r in evaluated[0]["per_image"][:2]]
    gt = _ground_truth(results, views, evaluated[0].get("background"))
    cols = 1 + len(evaluated)
    fig = Figure(figsize=(2.4 * cols, 2.5 * 2 * len(views) + 0.6), dpi=150)
    for v, view in enumerate(views):
        for c in range(cols):
            top = fig.add_subplot(2 * len(views), cols, (2 * v) * cols + c + 1)
            bottom = fig.add_subplot(2 * len(views), cols, (2 * v + 1) * cols + c + 1)
            _off(top)
            _off(bottom)
            if c == 0:
                if view in gt:
                    top.imshow(gt[view])
                else:
                    top.text(0.5, 0.5, "ground truth\nunavailable", ha="center", va="center", transform=top.transAxes)
                top.set_title("ground truth", fontsize=9)
                top.set_ylabel(view, fontsize=9)
                bottom.set_ylabel("|error|", fontsize=9)
                bottom.axis("off")
                continue
            rec = evaluated[c - 1]
            d = Path(rec["images_dir"])
            img, err = _read_png(d / f"{view}.png"), _read_png(d / f"{view}_error.png")
            per = next((p for p in rec["per_image"] if p["name"] == view), None)
            title = rec["preset"] + (f"\n{per['psnr']:.2f} dB" if per and per.get("psnr") is not None else "")
            top.set_title(title, fontsize=9)
            for ax, im, what in ((top, img, "render"), (bottom, err, "error map")):
                if im is None:
                    ax.text(0.5, 0.5, f"no {what}", ha="center", va="center", transform=ax.transAxes)
                else:
                    ax.imshow(im, interpolation="nearest")
            if c == 1:
                bottom.set_ylabel(f"|error| (0-{ERROR_VMAX})", fontsize=8)
    fig.suptitle("Figure 7: visual comparison on test views (top: render, bottom: error map)", fontsize=10)
    path = fig_dir / "fig7_visual_comparison.png"
    fig.savefig(path)
    return path


def _psnr_vs_time(fig_dir: Path, recs: list[dict], levels) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    all_t = [p["time"] for r in recs for p in r.get("val_curve") or []]
    scale, unit = _unit(all_t)
    for i, r in enumerate(recs):
        curve = r.get("val_curve") or []
        if not curve:
            continue
        t = [p["time"] / scale for p in curve]
        y = [p["val_psnr"] for p in curve]
        ax.plot(t, y, marker="o", markersize=3, color=_color(r["preset"], i), label=r["preset"])
    for lv in levels:
        ax.axhline(lv, color="#999999", lw=0.8, ls="--")
        ax.annotate(f"{lv} dB", (0, lv), xycoords=("axes fraction", "data"), fontsize=7, color="#777777",
                    xytext=(2, 2), textcoords="offset points")
    ax.set_xlabel(f"training time ({unit})")
    ax.set_ylabel("validation PSNR (dB)")
    ax.set_title("Validation PSNR against training time")
    ax.grid(alpha=0.3)
    if any(r.get("val_curve") for r in recs):
        ax.legend(fontsize=8, loc="lower right")
    path = fig_dir / "psnr_vs_time.png"
    fig.savefig(path)
    return path


def _samples_panel(fig_dir: Path, evaluated: list[dict]) -> Path:
    from matplotlib.figure import Figure

    view = evaluated[0]["per_image"][0]["name"]
    n = len(evaluated)
    fig = Figure(figsize=(2.4 * n + 1.0, 3.0), dpi=120)
    im = None
    axes = [fig.add_subplot(1, n, i + 1) for i in range(n)]
    for ax, rec in zip(axes, evaluated):
        _off(ax)
        png = _read_png(Path(rec["images_dir"]) / f"{view}_samples.png")
        per = next((p for p in rec["per_image"] if p["name"] == view), None)
        spr = per.get("samples_per_ray") if per else None
        ax.set_title(rec["preset"] + (f"\nmean {spr:.1f} samples/ray" if spr is not None else ""), fontsize=9)
        if png is None:
            ax.text(0.5, 0.5, "no samples map", ha="center", va="center", transform=ax.transAxes)
            continue
        im = ax.imshow(decode_heat_map(png, SAMPLES_VMAX), cmap="hot", vmin=0, vmax=SAMPLES_VMAX,
                       interpolation="nearest")
    if im is not None:
        cb = fig.colorbar(im, ax=axes, shrink=0.8)
        cb.set_label(f"samples per pixel (clipped at {SAMPLES_VMAX:.0f})", fontsize=8)
    fig.suptitle(f"Samples per pixel on test view {view}", fontsize=10)
    path = fig_dir / "samples_per_pixel.png"
    fig.savefig(path)
    return path


def make_figures(results: dict, fig_dir: str | Path) -> tuple[list[Path], Optional[str]]:
    """Writes the figures into ``fig_dir``; returns (the PNGs written, why any were not, or None).

    Raises ImportError where matplotlib is missing."""
    import matplotlib  # noqa: F401  (the ImportError the caller reports)

    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    recs = results["presets"]
    names = [r["preset"] for r in recs]
    paper = results.get("paper") or {}
    pc = paper.get("change_percent", {})
    pn, pp = paper.get("nerf", {}), paper.get("ppo-nerf", {})
    where = f"{results.get('device', {}).get('resolved', '?')}, {results.get('budget', {}).get('kind', '?')} budget"
    made, skipped = [], []

    train = [r.get("train_seconds") for r in recs]
    scale, unit = _unit([t for t in train if t is not None])
    made.append(_bars(fig_dir, "fig4_training_time.png", "Figure 4: training time", f"training time ({unit})", names,
                      train, f"ours: {where}. Paper: NeRF {pn.get('train_hours')} h -> PPO-NeRF "
                      f"{pp.get('train_hours')} h ({pc.get('train')}%)", ".3g", scale=scale))
    made.append(_bars(fig_dir, "fig5_rendering_time.png", "Figure 5: rendering time per test image",
                      "seconds per image (median)", names, [r.get("render_seconds_per_image") for r in recs],
                      f"ours: {where}. Paper: NeRF {pn.get('render_seconds')} s -> PPO-NeRF {pp.get('render_seconds')} s "
                      f"({pc.get('render')}%)", ".3g"))
    kinds = sorted({r.get("train_peak_memory_kind") for r in recs if r.get("train_peak_memory_kind")})
    kind_text = ", ".join(memory_kind_text(k) for k in kinds)
    made.append(_bars(fig_dir, "fig6_memory.png", "Figure 6: peak memory", f"MiB ({kind_text or '-'})", names,
                      [r.get("train_peak_memory_mb") for r in recs],
                      f"ours: {where}. Paper (VRAM): NeRF {pn.get('vram_mib')} MiB -> PPO-NeRF {pp.get('vram_mib')} MiB "
                      f"({pc.get('vram')}%)", ".0f", first_label="training",
                      second=("evaluation", [r.get("eval_peak_memory_mb") for r in recs])))
    made.append(_psnr_vs_time(fig_dir, recs, PSNR_LEVELS))
    evaluated = [r for r in recs if r.get("images_dir") and r.get("per_image") and not r.get("error")]
    if evaluated:
        made.append(_visual_comparison(fig_dir, results, evaluated))
        made.append(_samples_panel(fig_dir, evaluated))
    else:
        skipped.append("fig7_visual_comparison.png and samples_per_pixel.png: no preset was evaluated")
    return made, "; ".join(skipped) or None
