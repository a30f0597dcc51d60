"""`ppo-nerf samplers`: one trained field rendered with every sampler that can run on it, and the
Pareto front of each (PSNR against samples per ray).

One operating point per sampler hides the trade-off each makes; on one field, with the sampler the
only thing that changes, the fronts say which sampler buys more quality per sample. The samplers:
- uniform: all 192 intervals;
- occupancy: the run's grid, with early termination at several thresholds (0: none);
- gate: the PPO agent's gate alone (every decidable interval, the policy's output ignored), through
  the agent's own code path;
- rule: the closed-form transmittance rule on the same grid opacities the agent reads
  (samplers/transmittance_rule.py) at several (tau, epsilon);
- policy: the agent at several thresholds, with and without early termination, gated by the grid
  (whatever the run trained with), and at a few thresholds without the gate;
- proposal: the run's proposal networks drawing several numbers of final samples (samples per ray
  counts the field's evaluations, not the proposal networks' cheaper ones).
The gate and policy points exist for PPO runs only, the proposal points for proposal runs, whose
occupancy and rule points read a grid distilled from the field (``distill_grid``, as the web export).
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import torch

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.metrics import psnr, ssim
from ppo_nerf.eval.render import render_view, timed_render_view
from ppo_nerf.files import write_json
from ppo_nerf.models import NGPModel
from ppo_nerf.pipeline import load_run, resolve_device
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridConfig, OccupancyGridSampler, distill_grid
from ppo_nerf.samplers.ppo import PPOSampler
from ppo_nerf.samplers.proposal import ProposalSampler
from ppo_nerf.samplers.transmittance_rule import TransmittanceRuleSampler
from ppo_nerf.samplers.uniform import UniformSampler, UniformSamplerConfig
from ppo_nerf.sizes import AUTO, Size

SAMPLERS = ("uniform", "occupancy", "gate", "rule", "policy", "proposal")
"""The sampler names of samplers.json, in plotting order."""


@dataclass
class SweepConfig:
    """The settings each sampler is rendered at."""

    early_terminations: tuple = (0.0, 1e-4, 1e-3, 1e-2, 3e-2)
    """Transmittance thresholds of the grid's early termination (0: none)."""
    rule_taus: tuple = (0.005, 0.05, 0.3)
    """Grid opacities above which the rule keeps an interval."""
    rule_epsilons: tuple = (1e-8, 1e-6, 1e-4, 1e-2)
    """Transmittances of the kept intervals below which the rule stops."""
    policy_thresholds: tuple = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    """Probabilities above which the policy samples an interval."""
    policy_early_termination: float = 1e-4
    """The early-termination threshold of the policy's "with early termination" points."""
    ungated_thresholds: tuple = (0.3, 0.5, 0.7)
    """Policy thresholds also rendered without the gate (the policy alone decides every interval)."""
    proposal_samples: tuple = (8, 16, 24, 32, 48, 64)
    """Final samples per ray the proposal networks draw (proposal runs)."""


def pareto_front(points: list[dict]) -> list[int]:
    """Indices of the points no other beats: none with fewer (or as many) samples per ray has a
    higher PSNR. Sorted by samples per ray."""
    order = sorted(range(len(points)), key=lambda i: (points[i]["samples_per_ray"], -points[i]["psnr"]))
    front, best = [], -float("inf")
    for i in order:
        if points[i]["psnr"] > best:
            front.append(i)
            best = points[i]["psnr"]
    return front


def _with(obj, **cfg_changes):
    """A shallow copy of a sampler with other config values: the grid and agent it reads are shared."""
    clone = copy.copy(obj)
    clone.cfg = dataclasses.replace(obj.cfg, **cfg_changes)
    return clone


def variants(model: NGPModel, sweep: SweepConfig) -> Iterator[tuple[str, dict, Sampler]]:
    """(name, setting, sampler) for every point the run's sampler allows, all over the run's grid (a
    fresh, all-occupied one where the agent read none, as it was never refreshed)."""
    sampler, grid = model.sampler, model.grid
    if isinstance(sampler, PPOSampler):
        occ_cfg, ppo = sampler.cfg.occupancy, sampler
    elif isinstance(sampler, OccupancyGridSampler):
        occ_cfg, ppo = sampler.cfg, None
    elif isinstance(sampler, ProposalSampler):
        occ_cfg, ppo = OccupancyGridConfig(), None
        grid = distill_grid(model.density_fn, model.space, occ_cfg)
        for n in sweep.proposal_samples:
            yield "proposal", {"n_samples": n}, _with(sampler, n_samples=n)
    else:
        raise PPONeRFError(f"samplers compares samplers over a hash-grid run's occupancy grid; this run's sampler "
                           f"is {type(sampler).__name__}")
    grid = grid if grid is not None else OccupancyGrid(occ_cfg, model.space).to(model.aabb.device)
    n_bins = occ_cfg.n_bins
    yield "uniform", {"n_bins": n_bins}, UniformSampler(UniformSamplerConfig(n_bins=n_bins))
    for et in sweep.early_terminations:
        yield "occupancy", {"early_termination": et}, \
            OccupancyGridSampler(dataclasses.replace(occ_cfg, early_termination=et), grid)
    for tau in sweep.rule_taus:
        for eps in sweep.rule_epsilons:
            yield "rule", {"tau": tau, "epsilon": eps}, TransmittanceRuleSampler(grid, tau, eps, n_bins)
    if ppo is None:
        return
    # threshold -1: every probability passes, so the mask is the gate (decidable intervals) alone
    yield "gate", {"early_termination": 0.0}, _with(ppo, threshold=-1.0, early_termination=0.0, occupancy_gate=True)
    for th in sweep.policy_thresholds:
        for et in (0.0, sweep.policy_early_termination):
            yield "policy", {"threshold": th, "early_termination": et, "gate": True}, \
                _with(ppo, threshold=th, early_termination=et, occupancy_gate=True)
    for th in sweep.ungated_thresholds:
        yield "policy", {"threshold": th, "early_termination": 0.0, "gate": False}, \
            _with(ppo, threshold=th, early_termination=0.0, occupancy_gate=False)


def compare_samplers(run_dir: Path, output: Path, data: Optional[str] = None, split: str = "test",
                     max_views: Optional[int] = None, device: str = "auto", sweep: Optional[SweepConfig] = None,
                     command: Optional[str] = None, plot: bool = True, print_fn=print,
                     render_chunk: Size = AUTO) -> dict:
    """Renders the run's field with every sampler variant; writes OUTPUT/samplers.json and
    OUTPUT/pareto.png; returns the JSON's dict (``render_chunk`` as in ``pipeline.load_run``)."""
    sweep = sweep or SweepConfig()
    dev = resolve_device(device)
    cfg, model, step, ckpt = load_run(Path(run_dir), dev, render_chunk=render_chunk)
    if cfg.model.field_type != "ngp":
        raise PPONeRFError(f"{run_dir}: samplers compares samplers on a hash-grid field, not {cfg.model.field_type!r}")
    dataset = load_dataset(data or cfg.data, split, cfg.downscale)
    n_views = len(dataset) if max_views is None else min(max_views, len(dataset))
    background = torch.tensor(cfg.background, dtype=torch.float32)
    targets = dataset.rgb(background)
    space = model.space
    output = Path(output)
    chunk = cfg.train.render_chunk

    points = []
    todo = list(variants(model, sweep))
    for k, (name, setting, sampler) in enumerate(todo, 1):
        m = NGPModel(space, model.field, sampler.to(dev)).eval()
        render_view(m, dataset.cameras, 0, space, background, chunk=chunk)  # warm-up: allocation, kernel choice
        psnrs, ssims, spr, secs = [], [], [], []
        for i in range(n_views):
            out, seconds = timed_render_view(m, dataset.cameras, i, space, background, chunk, dev)
            secs.append(seconds)
            psnrs.append(psnr(out["rgb"], targets[i]))
            ssims.append(ssim(out["rgb"], targets[i]))
            spr.append(float(out["samples_per_ray"].float().mean()))
        p = {"sampler": name, "setting": setting, "psnr": statistics.fmean(psnrs), "ssim": statistics.fmean(ssims),
             "samples_per_ray": statistics.fmean(spr), "render_seconds_per_image": statistics.median(secs)}
        points.append(p)
        print_fn(f"[{k}/{len(todo)}] {name:9s} {_setting_text(setting):40s} PSNR {p['psnr']:.2f} dB, "
                 f"{p['samples_per_ray']:6.2f} samples/ray, {p['render_seconds_per_image']:.3f} s/image")
    fronts = {}
    for name in SAMPLERS:
        idx = [i for i, p in enumerate(points) if p["sampler"] == name]
        if idx:
            fronts[name] = [idx[j] for j in pareto_front([points[i] for i in idx])]
    report = {"run": str(run_dir), "step": step, "checkpoint": ckpt.name, "method": cfg.method,
              "data": str(data or cfg.data), "split": split, "views": n_views, "downscale": cfg.downscale,
              "device": str(dev), "command": command, "sweep": dataclasses.asdict(sweep), "points": points,
              "fronts": fronts}
    output.mkdir(parents=True, exist_ok=True)
    write_json(output / "samplers.json", report)
    if plot:
        try:
            from ppo_nerf.eval.pareto_plot import plot_fronts

            plot_fronts(report, output / "pareto.png")
        except ImportError as e:
            print_fn(f"pareto.png skipped: matplotlib is not installed ({e}); pip install -e '.[figures]'")
    return report


def _setting_text(setting: dict) -> str:
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in setting.items())
