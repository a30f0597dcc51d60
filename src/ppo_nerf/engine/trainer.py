"""The training loop: random rays from all training images -> sampler -> field -> renderer -> MSE.

Read top to bottom: setup (or resume), then one step (learning rate, rays, render, loss, Adam,
sampler hook, batch resize), then logging, validation and checkpoints; last, how the run ended.

Under ``torchrun`` every rank runs this same loop on its own rays and DistributedDataParallel keeps
the field one model (engine/distributed.py says what is shared how); rank 0 writes the run folder.

A run ends when its budget is spent (steps or seconds), on SIGINT/SIGTERM (after the current
step, with a checkpoint: `ppo-nerf train --resume RUN` continues exactly there), or after too
many non-finite losses or gradients in a row (each one skips its step; the checkpoints before are
kept as they were).
"""

from __future__ import annotations

import errno
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional

import torch
from tqdm.auto import tqdm

from ppo_nerf.checkpoints import latest_good_checkpoint, save_checkpoint
from ppo_nerf.configs import RunConfig
from ppo_nerf.data.dataset import SceneDataset, load_dataset
from ppo_nerf.data.images import composite
from ppo_nerf.engine import distributed
from ppo_nerf.engine import state as train_state
from ppo_nerf.engine.optim import budget_progress, lr_scale, make_optimizer, set_lr
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.engine.preflight import check_output_folder, checkpoint_bytes
from ppo_nerf.engine.run_log import NullLog, RunLog
from ppo_nerf.engine.signals import NAMES, StopRequests
from ppo_nerf.engine.validation import Validator
from ppo_nerf.errors import TrainingError
from ppo_nerf.eval.metrics import psnr_from_mse
from ppo_nerf.eval.scene_info import scene_info, write_scene_info
from ppo_nerf.fields.ngp import max_resolution_from_scene
from ppo_nerf.fields.precision import describe, resolve_precision
from ppo_nerf.files import write_json
from ppo_nerf.models import Model
from ppo_nerf.pipeline import build_model, model_state, restore_model, save_config

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}
"""How `ppo-nerf train` exits after a signal (128 + the signal's number, as shells report it)."""


def scene_box(cfg: RunConfig, data: SceneDataset) -> torch.Tensor:
    """Bounded or unbounded (``cfg.model.unbounded``, chosen from the data where it is None and saved
    so), and the box (2, 3) the model is built over: the scene box, or an unbounded scene's inner box."""
    m = cfg.model
    if m.unbounded is None:
        m.unbounded = m.field_type == "ngp" and data.aabb_scale > 1
    if m.unbounded and m.field_type != "ngp":
        raise TrainingError(f"{cfg.method}: an unbounded scene needs the hash-grid field (model.unbounded=false "
                            "trains the original NeRF inside the scene box)")
    return data.inner_aabb if m.unbounded else data.aabb


def set_scene_resolution(cfg: RunConfig, data: SceneDataset, aabb: torch.Tensor) -> None:
    """The hash grid's N_max from the images and the cameras, where the config asks for it."""
    if cfg.model.field_type == "ngp" and cfg.model.auto_max_resolution:
        info = scene_info(data)
        cfg.model.ngp.grid.max_resolution = max_resolution_from_scene(aabb, info["focal"], info["camera_distance"],
                                                                      unbounded=bool(cfg.model.unbounded))


def train(cfg: RunConfig, run_dir: Path, quiet: bool = False,
          on_step: Optional[Callable[[int, Model], None]] = None, resume: bool = False) -> dict:
    """Train a model as `cfg` says and save it in `run_dir` (with ``resume``, continue the run there
    from its last good checkpoint). Returns a summary dict; ``summary["stopped_by"]`` says why it ended.
    Under torchrun, every rank calls this; only rank 0 prints and writes."""
    with distributed.session(cfg.device) as (world, device):
        return _train(cfg, Path(run_dir), world, device, quiet or not world.is_main, on_step, resume)


def _train(cfg: RunConfig, run_dir: Path, world: distributed.World, device: torch.device, quiet: bool,
           on_step: Optional[Callable[[int, Model], None]], resume: bool) -> dict:
    torch.manual_seed(cfg.seed)
    tc = cfg.train
    main = world.is_main
    say = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))

    # ---- setup: data, model, optimiser, checks, logs
    train_data = load_dataset(cfg.data, "train", cfg.downscale)
    val_data = load_dataset(cfg.data, "val", cfg.downscale)
    box = scene_box(cfg, train_data)
    set_scene_resolution(cfg, train_data, box)
    if cfg.model.field_type == "ngp":  # "auto" saved resolved, so eval and --resume run what training ran
        cfg.model.ngp.precision = resolve_precision(cfg.model.ngp.precision, device)
        say(describe(cfg.model.ngp.precision, device))
    model = build_model(cfg, box).to(device).train()
    space = model.space
    optimizer = make_optimizer(model, tc)
    progress = train_state.Progress(n_rays=tc.initial_rays)
    if resume:
        path, ckpt = latest_good_checkpoint(run_dir, warn=say, require="train_state")
        model.load_state_dict(restore_model(cfg, ckpt, path).state_dict())
        progress = train_state.restore(ckpt["train_state"], optimizer, model)
        say(f"resuming {run_dir} from {path.name} (step {progress.step}, {progress.elapsed:.0f} s trained)")
    # Each rank its own rays from here on (rank 0 goes on with the run's own generator).
    distributed.seed_rank(world, cfg.seed, progress.step)
    step_fn = distributed.wrap(model, optimizer, device) if world.distributed else None
    if main:
        check_output_folder(run_dir, checkpoint_bytes(model, optimizer), tc.keep_checkpoints + 1)
    cfg.sessions = tuple(cfg.sessions) + ({"started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                                           "from_step": progress.step, "max_steps": tc.max_steps,
                                           "max_time": tc.max_time, "resumed": resume,
                                           "world_size": world.world_size},)
    if main:
        save_config(run_dir, cfg)
        write_scene_info(run_dir, train_data)
    pixels = PixelSampler(train_data, device)
    eval_bg = torch.tensor(cfg.background, dtype=torch.float32, device=device)
    validator = Validator(val_data, space, device, eval_bg.cpu(), chunk=tc.render_chunk) if main else None
    log = RunLog(run_dir) if main else NullLog()

    def checkpoint() -> Path:
        state = {**model_state(model, box), "train_state": train_state.capture(progress, optimizer, model)}
        return save_checkpoint(run_dir, state, progress.step, keep=tc.keep_checkpoints, keep_every=tc.keep_every)

    p = progress
    t0 = time.perf_counter() - p.elapsed  # the budget counts every session of the run
    last_val = -math.inf
    val = {}
    nonfinite_streak = 0
    stopped_by = "max_steps"
    last_saved: Optional[Path] = path if resume else None
    # The bar counts seconds under a time budget, steps otherwise.
    by_time = tc.max_time is not None
    bar = tqdm(total=round(tc.max_time) if by_time else tc.max_steps, initial=round(p.elapsed) if by_time else p.step,
               unit="s" if by_time else "step", disable=quiet, dynamic_ncols=True, desc=cfg.method, mininterval=1.0)
    window = _Window()
    stop = StopRequests(quiet)
    with stop:
        try:
            while p.step < tc.max_steps:
                # Rank 0's clock and any rank's signal: every rank decides alike, at the same step.
                p.elapsed, signum = distributed.rank0_clock(time.perf_counter() - t0, stop.signum)
                if tc.max_time is not None and p.elapsed >= tc.max_time:
                    stopped_by = "max_time"
                    break
                if signum:
                    stopped_by = NAMES.get(signum, "SIGTERM")
                    break
                p.step += 1
                step = p.step
                # ---- one step
                progress_frac = budget_progress(step, p.elapsed, tc)
                set_lr(optimizer, lr_scale(step, progress_frac, tc))

                rays, rgba = pixels(p.n_rays, space)
                bg = torch.rand(p.n_rays, 3, device=device) if tc.random_background else eval_bg.expand(p.n_rays, 3)
                target = composite(rgba, bg)
                if step_fn is not None:
                    loss, out = step_fn(rays, bg, target)  # DDP: the backward all-reduces the gradients
                else:
                    out = model.render_rays(rays, bg)
                    loss = model.training_loss(out, target)
                optimizer.zero_grad(set_to_none=True)
                loss_finite = bool(torch.isfinite(loss))
                finite = loss_finite
                if finite or step_fn is not None:
                    # Under DDP every rank joins the all-reduce, a non-finite loss too: the mean gradient
                    # is then non-finite on every rank, and every rank skips the step alike.
                    loss.backward()
                    finite = _gradients_finite(optimizer)
                if finite:
                    optimizer.step()
                    hook_stats = model.update(step, rays=rays, out=out, target=target, background=bg,
                                              progress=progress_frac)
                    nonfinite_streak = 0
                else:
                    # A NaN or inf would reach Adam's moments and from there every hash entry: skip the
                    # step for the field and the sampler alike.
                    optimizer.zero_grad(set_to_none=True)
                    hook_stats = {}
                    p.skipped_steps += 1
                    nonfinite_streak += 1
                    if nonfinite_streak >= tc.max_nonfinite_steps:
                        stopped_by = "nonfinite"
                        break

                # Over every rank: the mean loss, the samples and rays of the whole (global) batch.
                loss_value, loss_finite, n_samples, step_rays = distributed.global_step_stats(
                    float(loss.detach()), loss_finite, int(out["samples_per_ray"].sum()), p.n_rays)
                p.rays_seen += step_rays
                if finite and loss_finite:
                    window.add(loss_value, n_samples, step_rays)
                # Keep the samples per step (per rank) near the target: this bounds time and memory per step.
                ratio = tc.target_samples_per_step * world.world_size / max(n_samples, 1)
                p.n_rays = int(min(max(p.n_rays * min(max(ratio, 0.5), 2.0), tc.min_rays), tc.max_rays))

                # ---- logging, validation, checkpoints
                if step % tc.log_every == 0 or step == 1:
                    rec = {"step": step, "time": time.perf_counter() - t0, **window.record(),
                           "lr": optimizer.param_groups[0]["lr"], "n_rays": p.n_rays,
                           "skipped_steps": p.skipped_steps, **hook_stats}
                    log.scalars(rec, step)
                    log.line(rec)
                    bar.set_postfix(step=step, psnr=f"{rec['psnr']:.2f}", spr=f"{rec['samples_per_ray']:.1f}",
                                    rays_s=f"{rec['rays_per_s']:.0f}", val=f"{val.get('psnr', float('nan')):.2f}")
                    window = _Window()
                if main and time.perf_counter() - last_val >= tc.val_every_seconds:
                    val = validator(model)
                    last_val = time.perf_counter()
                    log.scalars(val, step, prefix="val")
                    log.line({"step": step, "time": last_val - t0, "val_psnr": val["psnr"],
                              "val_samples_per_ray": val["samples_per_ray"]})
                if main and step % tc.checkpoint_every == 0:
                    p.elapsed = time.perf_counter() - t0
                    last_saved = _save_or_warn(checkpoint, last_saved, say) or last_saved
                if main and on_step is not None:
                    on_step(step, model)
                bar.update(min(round(time.perf_counter() - t0), bar.total) - bar.n if by_time else 1)
        except KeyboardInterrupt:  # SIGINT before the handlers were in place, or in a library caller's thread
            stopped_by = "SIGINT"
        finally:
            bar.close()
            p.elapsed = time.perf_counter() - t0
            interrupted = stopped_by in EXIT_CODES
            save_error: Optional[TrainingError] = None
            if main and p.step > 0 and stopped_by != "nonfinite" and (last_saved is None or not last_saved.name.endswith(
                    f"{p.step:09d}.ckpt")):
                try:
                    last_saved = _save_or_warn(checkpoint, last_saved, say, final=True)
                except TrainingError as e:
                    save_error, stopped_by = e, "save_failed"
            # A signal asks for a quick exit: the last validation is skipped (it can take seconds).
            if main and p.step > 0 and not interrupted and stopped_by in ("max_steps", "max_time"):
                val = validator(model)
            summary = {"steps": p.step, "train_seconds": p.elapsed,
                       "rays_per_second": p.rays_seen / max(p.elapsed, 1e-9),
                       "steps_per_second": p.step / max(p.elapsed, 1e-9),
                       "precision": cfg.model.ngp.precision if cfg.model.field_type == "ngp" else "fp32",
                       "final_val_psnr": val.get("psnr"), "final_val_samples_per_ray": val.get("samples_per_ray"),
                       "device": str(device), "stopped_by": stopped_by, "skipped_steps": p.skipped_steps,
                       "checkpoint": str(last_saved) if last_saved else None, "world_size": world.world_size}
            log.line({"summary": summary})
            if main:
                write_json(run_dir / "train_summary.json", summary)
            log.close()
    if save_error is not None:
        raise save_error
    if stopped_by == "nonfinite":
        raise TrainingError(f"{run_dir}: stopped at step {p.step} after {nonfinite_streak} non-finite losses or "
                            f"gradients in a row; the last good checkpoint is "
                            f"{last_saved.name if last_saved else 'none (no step was saved)'}")
    if interrupted:
        say(f"{stopped_by}: stopped at step {p.step}; saved {last_saved}. Continue with: "
            f"ppo-nerf train --resume {run_dir}")
    elif not quiet:
        print(f"trained {p.step} steps in {p.elapsed:.1f} s; val PSNR {summary['final_val_psnr']:.2f} dB at "
              f"{summary['final_val_samples_per_ray']:.1f} samples/ray; saved {last_saved}")
    return summary


def _gradients_finite(optimizer: torch.optim.Optimizer) -> bool:
    """Whether every gradient is finite: one max-abs reduction per tensor, a single read of the
    gradients (Adam's step reads them three times)."""
    grads = [q.grad for g in optimizer.param_groups for q in g["params"] if q.grad is not None]
    if not grads:
        return True
    return bool(torch.isfinite(torch.stack([torch.linalg.vector_norm(g, ord=math.inf) for g in grads])).all())


def _save_or_warn(checkpoint: Callable[[], Path], last_saved: Optional[Path], say: Callable[[str], None],
                  final: bool = False) -> Optional[Path]:
    """Writes a checkpoint; a write that fails (a full disk) keeps the previous one and says so, and
    on the final save it ends the run with exit code 1."""
    try:
        return checkpoint()
    except OSError as e:
        kept = f"the previous checkpoint {last_saved} is kept" if last_saved else "no checkpoint was saved before"
        what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or type(e).__name__)
        if final:
            raise TrainingError(f"could not write the last checkpoint ({what}); {kept}") from None
        say(f"warning: could not write a checkpoint ({what}); {kept}; training goes on")
        return None


class _Window:
    """Loss, samples and rays since the last log line: what the line reports as means and rates."""

    def __init__(self) -> None:
        self.loss, self.samples, self.rays, self.n = 0.0, 0, 0, 0
        self.t = time.perf_counter()

    def add(self, loss: float, samples: int, rays: int) -> None:
        self.loss += loss
        self.samples += samples
        self.rays += rays
        self.n += 1

    def record(self) -> dict[str, float]:
        mse = self.loss / max(self.n, 1)
        return {"loss": mse, "psnr": psnr_from_mse(mse), "samples_per_ray": self.samples / max(self.rays, 1),
                "rays_per_s": self.rays / max(time.perf_counter() - self.t, 1e-9)}
