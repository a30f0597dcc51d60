"""pareto.png of `ppo-nerf samplers`: PSNR against samples per ray, every point faint and each
sampler's Pareto front drawn through its best points (matplotlib, the `figures` extra)."""

from __future__ import annotations

from pathlib import Path

COLOURS = {"uniform": "#7f7f7f", "occupancy": "#1f77b4", "gate": "#9467bd", "rule": "#2ca02c", "policy": "#d62728",
           "proposal": "#ff7f0e"}


def plot_fronts(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = report["points"]
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=120)
    for name, front in report["fronts"].items():
        mine = [p for p in points if p["sampler"] == name]
        c = COLOURS.get(name, "black")
        ax.scatter([p["samples_per_ray"] for p in mine], [p["psnr"] for p in mine], color=c, alpha=0.3, s=18)
        xs = [points[i]["samples_per_ray"] for i in front]
        ys = [points[i]["psnr"] for i in front]
        ax.plot(xs, ys, "-o", color=c, ms=4, label=f"{name} ({len(mine)} settings)")
    ax.set_xscale("log")
    ax.set_xlabel("samples per ray (log)")
    ax.set_ylabel(f"PSNR on {report['split']} ({report['views']} views), dB")
    ax.set_title(f"{report['method']} field, step {report['step']}: one field, every sampler")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
