"""The training loop: random rays from all training images -> sampler -> field -> renderer -> MSE.

Read top to bottom (``Trainer``): setup (or resume); ``train_step``, one step on a screen (learning
rate, rays, render, loss, Adam, the occupancy grid's refresh and the PPO agent's update, by name,
batch resize); ``run``, the loop around it with logging, validation and checkpoints; ``finish``,
how the run ended.

Under ``torchrun`` every rank runs this same loop on its own rays and DistributedDataParallel keeps
the field one model (engine/distributed.py says what is shared how); rank 0 writes the run folder.

A run ends when its budget is spent (steps or seconds), on SIGINT/SIGTERM (after the current
step, with a checkpoint: `ppo-nerf train --resume RUN` continues exactly there), or after too
many non-finite losses or gradients in a row (each one skips its step; the checkpoints before are
kept as they were).
"""

from __future__ import annotations

import dataclasses
import errno
import math
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional

import torch
from tqdm.auto import tqdm

from ppo_nerf import exit_codes
from ppo_nerf.allocator import huge_pages_state
from ppo_nerf.checkpoints import save_checkpoint
from ppo_nerf.configs import RunConfig
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import composite
from ppo_nerf.encodings.hash_grid import HashGridEncoding
from ppo_nerf.engine import distributed
from ppo_nerf.engine import state as train_state
from ppo_nerf.engine.checkpointer import Checkpointer, resume_point
from ppo_nerf.engine.optim import budget_progress, lr_scale, make_optimizer, set_lr
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.engine.preflight import check_output_folder, checkpoint_bytes, clear_run
from ppo_nerf.engine.run_log import NullLog, RunLog
from ppo_nerf.engine.signals import NAMES, StopRequests
from ppo_nerf.engine.validation import Validator
from ppo_nerf.errors import TrainingError
from ppo_nerf.eval.metrics import psnr_from_mse
from ppo_nerf.eval.scene_info import write_scene_info
from ppo_nerf.fields.precision import describe, resolve_precision
from ppo_nerf.files import write_json
from ppo_nerf.models import Model
from ppo_nerf.pipeline import build_model, fit_to_scene, model_state, restore_model, save_config
from ppo_nerf.samplers import occupancy_march
from ppo_nerf.samplers.occupancy import OccupancyGridSampler
from ppo_nerf.samplers.visibility import cells_seen
from ppo_nerf.sizes import render_chunk, training_sizes


def train(cfg: RunConfig, run_dir: Path, quiet: bool = False,
          on_step: Optional[Callable[[int, Model], None]] = None, resume: bool = False,
          overwrite: bool = False) -> dict:
    """Train a model as `cfg` says and save it in `run_dir` (with ``resume``, continue the run there
    from its last good checkpoint). Returns a summary dict; ``summary["stopped_by"]`` says why it ended.
    ``overwrite``: an earlier run in ``run_dir`` is removed first (after the folder is found writable).
    Under torchrun, every rank calls this; only rank 0 prints and writes."""
    with distributed.session(cfg.device) as (world, device):
        trainer = Trainer(cfg, Path(run_dir), world, device, quiet or not world.is_main, resume,
                          overwrite=overwrite and not resume)
        return trainer.run(on_step)


@dataclass
class StepStats:
    """What one training step reports to the loop: over every rank, for the log and the batch size."""

    loss: float
    """The step's mean loss (meaningless where ``finite`` is False)."""
    finite: bool
    """Loss and gradients were finite, so the step was taken (else it was skipped)."""
    n_samples: int
    """Samples the field evaluated in the step."""
    n_rays: int
    """Rays in the step's batch."""
    hooks: dict
    """What the occupancy grid's refresh and the agent's update logged (0-dim tensors stay on the
    device until a log line reads them)."""


class Trainer:
    """Setup (here), then ``train_step`` until the budget, a signal or non-finite values end the run
    (``run``), then ``finish``: the last checkpoint, validation and the summary."""

    def __init__(self, cfg: RunConfig, run_dir: Path, world: distributed.World, device: torch.device,
                 quiet: bool, resume: bool, overwrite: bool = False):
        torch.manual_seed(cfg.seed)
        self.run_dir, self.world, self.device, self.quiet, self.resume = run_dir, world, device, quiet, resume
        self.say = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))
        train_data = load_dataset(cfg.data, "train", cfg.downscale, depth=cfg.train.depth_loss > 0)
        val_data = load_dataset(cfg.data, "val", cfg.downscale)
        cfg, self.box = fit_to_scene(cfg, train_data)
        cfg = training_sizes(cfg, device)  # "auto" batch sizes saved as this device's numbers
        if cfg.model.field_type == "ngp":  # "auto" saved resolved, so eval and --resume run what training ran
            cfg.model.ngp.precision = resolve_precision(cfg.model.ngp.precision, device)
        self.model = model = build_model(cfg, self.box).to(device).train()
        for enc in model.modules():  # on the CPU, the C++ hash grid is built (or loaded) here, not in the clock
            if isinstance(enc, HashGridEncoding):
                enc.backend_for(device)
        if isinstance(model.sampler, OccupancyGridSampler) and device.type == "cpu" and not model.space.unbounded:
            occupancy_march.EXTENSION.load()  # the grid's C++ walk likewise (its first march would build it)
        self.optimizer = make_optimizer(model, cfg.train)
        self.progress = train_state.Progress(n_rays=cfg.train.initial_rays)
        self.last_saved: Optional[Path] = None
        found = resume_point(run_dir, self.say) if resume else None
        self.resume = resume = found is not None  # a run killed before its first checkpoint starts over
        if resume:
            path, ckpt = found
            model.load_state_dict(restore_model(cfg, ckpt, path).state_dict())
            self.progress = train_state.restore(ckpt["train_state"], self.optimizer, model)
            self.last_saved = path
            self.say(f"resuming {run_dir} from {path.name} (step {self.progress.step}, "
                     f"{self.progress.elapsed:.0f} s trained)")
        # Each rank its own rays from here on (rank 0 goes on with the run's own generator).
        distributed.seed_rank(world, cfg.seed, self.progress.step)
        # One path for one process and for DDP: the step's forward is a FieldStep either way.
        self.step_fn = distributed.field_step(model, self.optimizer, device, world.distributed,
                                              cfg.train.distortion_loss, cfg.train.chroma_loss)
        if world.is_main:
            check_output_folder(run_dir, checkpoint_bytes(model, self.optimizer), cfg.train.keep_checkpoints + 1)
            if overwrite:
                clear_run(run_dir)
        session = {"started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                   "from_step": self.progress.step, "max_steps": cfg.train.max_steps,
                   "max_time": cfg.train.max_time, "resumed": resume, "world_size": world.world_size}
        self.cfg = cfg = dataclasses.replace(cfg, sessions=tuple(cfg.sessions) + (session,))
        if world.is_main:
            save_config(run_dir, cfg)
            write_scene_info(run_dir, train_data)
        self.pixels = PixelSampler(train_data, device)
        if cfg.train.depth_loss > 0 and not self.pixels.has_depth:
            self.say(f"note: depth loss {cfg.train.depth_loss:g} asked for, but {cfg.data} has no depth maps "
                     "(process-data writes them): training without it")
        self.eval_bg = torch.tensor(cfg.background, dtype=torch.float32, device=device)
        self.validator = Validator(val_data, model.space, device, self.eval_bg.cpu(),
                                   chunk=render_chunk(cfg, device)) if world.is_main else None
        self.log = RunLog(run_dir) if world.is_main else NullLog()
        self.saver = Checkpointer(cfg.train, self.progress, self.log)
        # which MLP kernel runs (the C++ one builds here on a first CPU run), for the log and the summary
        self.mlp_kernel = model.field.mlp_kernel(device) if cfg.model.field_type == "ngp" else "torch"
        if cfg.model.field_type == "ngp":  # in the log, not on stderr: a user's error stays one line there
            self.log.line({"step": self.progress.step, "precision": describe(cfg.model.ngp.precision, device),
                           "mlp_kernel": self.mlp_kernel})
        self.huge_pages = huge_pages_state()  # fixed for the process: torch read it at its first allocation
        self.log.line({"step": self.progress.step, "huge_pages": self.huge_pages})
        if model.grid is not None and model.grid.cfg.cull_unseen:  # again on resume: the mask is not saved
            seen = cells_seen(model.space, model.grid.cfg.resolution, train_data.cameras.to(device)) > 0
            model.grid.mark_unseen(seen)
            self.log.line({"step": self.progress.step, "sampler/unseen_fraction": 1.0 - seen.float().mean().item()})
        tc = cfg.train  # the sizes this device got (sizes.py), in the log beside the precision
        self.log.line({"step": self.progress.step, "sizes": {"target_samples_per_step": tc.target_samples_per_step,
                                                             "max_rays": tc.max_rays,
                                                             "render_chunk": render_chunk(cfg, device)}})

    def train_step(self) -> StepStats:
        """One optimisation step: learning rate, rays, render, loss, backward, Adam, then the grid's
        refresh and the agent's update, and the next batch's size."""
        p, tc, model, opt = self.progress, self.cfg.train, self.model, self.optimizer
        p.step += 1
        progress = budget_progress(p.step, p.elapsed, tc)
        set_lr(opt, lr_scale(p.step, progress, tc))
        rays, rgba = self.pixels(p.n_rays, model.space)
        depth = None
        if tc.depth_loss > 0 and self.pixels.has_depth:  # rays of known depth join the batch at its end
            d_rays, d_rgba, d = self.pixels.depth_rays(tc.depth_rays, model.space)
            rays, rgba, depth = rays.cat(d_rays), torch.cat([rgba, d_rgba]), (p.n_rays, d, tc.depth_loss, tc.depth_margin)
        n = len(rays)
        bg = torch.rand(n, 3, device=self.device) if tc.random_background else self.eval_bg.expand(n, 3)
        target = composite(rgba, bg)
        loss, out = self.step_fn(rays, bg, target, progress, depth)  # under DDP the backward all-reduces the gradients
        opt.zero_grad(set_to_none=True)
        # A non-finite loss is backpropagated all the same: under DDP every rank must join the
        # all-reduce, and the mean gradient is then non-finite on every rank, which skips alike.
        loss.backward()
        # The step's one host read: loss, gradients' largest magnitude and samples, together.
        loss_value, grad_max, n_samples = torch.stack([
            loss.detach().double(), _gradient_max_abs(opt), out["samples_per_ray"].sum().double()]).tolist()
        loss_finite = math.isfinite(loss_value)
        finite = loss_finite and math.isfinite(grad_max)
        hooks: dict = {}
        if finite:
            opt.step()
            if model.grid is not None:
                hooks.update(model.grid.update(p.step, model.density_fn))
            if model.agent is not None:
                hooks.update(model.agent.update(out["rollout"], model.field, target, bg, p.step))
        else:
            # A NaN or inf would reach Adam's moments and from there every hash entry: the field, the
            # grid and the agent all skip the step.
            opt.zero_grad(set_to_none=True)
            p.skipped_steps += 1
        loss_value, loss_finite, n_samples, step_rays = distributed.global_step_stats(
            loss_value, loss_finite, int(n_samples), n)
        p.rays_seen += step_rays
        # Keep the samples per step (per rank) near the target: this bounds time and memory per step.
        ratio = tc.target_samples_per_step * self.world.world_size / max(n_samples, 1)
        p.n_rays = int(min(max(p.n_rays * min(max(ratio, 0.5), 2.0), tc.min_rays), tc.max_rays))
        return StepStats(loss_value, finite and loss_finite, n_samples, step_rays, hooks)

    def run(self, on_step: Optional[Callable[[int, Model], None]] = None) -> dict:
        """Steps until the budget, a signal or ``max_nonfinite_steps`` in a row end the run; then ``finish``."""
        p, tc, main = self.progress, self.cfg.train, self.world.is_main
        t0 = time.perf_counter() - p.elapsed  # the budget counts every session of the run
        self.clock = lambda: time.perf_counter() - t0
        by_time = tc.max_time is not None  # the bar counts seconds under a time budget, steps otherwise
        bar = tqdm(total=round(tc.max_time) if by_time else tc.max_steps, initial=round(p.elapsed) if by_time else p.step,
                   unit="s" if by_time else "step", disable=self.quiet, dynamic_ncols=True, desc=self.cfg.method,
                   mininterval=1.0)
        window, last_val, val, streak, stopped_by = _Window(), -math.inf, {}, 0, "max_steps"
        with StopRequests(self.quiet) as stop:
            try:
                while p.step < tc.max_steps:
                    # Rank 0's clock and any rank's signal: every rank decides alike, at the same step.
                    p.elapsed, signum = distributed.rank0_clock(self.clock(), stop.signum)
                    if by_time and p.elapsed >= tc.max_time:
                        stopped_by = "max_time"
                        break
                    if signum:
                        stopped_by = NAMES.get(signum, "SIGTERM")
                        break
                    st = self.train_step()
                    streak = 0 if st.finite else streak + 1
                    if streak >= tc.max_nonfinite_steps:
                        stopped_by = "nonfinite"
                        break
                    if st.finite:
                        window.add(st.loss, st.n_samples, st.n_rays)
                    if p.step % tc.log_every == 0 or p.step == 1:
                        window = self._log_line(window, st, bar, val)
                    if main and time.perf_counter() - last_val >= tc.val_every_seconds:
                        val, last_val = self._validate(), time.perf_counter()
                    if main and self.saver.due(p.step, self.clock()):
                        p.elapsed = self.clock()
                        self.last_saved = _save_or_warn(self.saver.timed(self.checkpoint), self.last_saved,
                                                        self.say) or self.last_saved
                    if main and on_step is not None:
                        on_step(p.step, self.model)
                    bar.update(min(round(self.clock()), bar.total) - bar.n if by_time else 1)
            except KeyboardInterrupt:  # SIGINT before the handlers were in place, or in a library caller's thread
                stopped_by = "SIGINT"
            finally:
                bar.close()
                summary, save_error = self.finish(stopped_by, val)
        if save_error is not None:
            raise save_error
        self._report(stopped_by, streak, summary)
        return summary

    def checkpoint(self) -> Path:
        tc = self.cfg.train
        state = {**model_state(self.model, self.box),
                 "train_state": train_state.capture(self.progress, self.optimizer, self.model)}
        return save_checkpoint(self.run_dir, state, self.progress.step, keep=tc.keep_checkpoints,
                               keep_every=tc.keep_every)

    def _log_line(self, window: "_Window", st: StepStats, bar, val: dict) -> "_Window":
        p = self.progress
        rec = {"step": p.step, "time": self.clock(), **window.record(), "lr": self.optimizer.param_groups[0]["lr"],
               "n_rays": p.n_rays, "skipped_steps": p.skipped_steps, **_host_values(st.hooks)}
        self.log.scalars(rec, p.step)
        self.log.line(rec)
        bar.set_postfix(step=p.step, psnr=f"{rec['psnr']:.2f}", spr=f"{rec['samples_per_ray']:.1f}",
                        rays_s=f"{rec['rays_per_s']:.0f}", val=f"{val.get('psnr', float('nan')):.2f}")
        return _Window()

    def _validate(self) -> dict:
        val = self.validator(self.model)
        self.log.scalars(val, self.progress.step, prefix="val")
        self.log.line({"step": self.progress.step, "time": self.clock(), "val_psnr": val["psnr"],
                       "val_samples_per_ray": val["samples_per_ray"]})
        return val

    def finish(self, stopped_by: str, val: dict) -> tuple[dict, Optional[TrainingError]]:
        """The last checkpoint (unless the last step is saved already), the last validation (not after a
        signal: it asks for a quick exit, and validation can take seconds) and the summary."""
        p, main = self.progress, self.world.is_main
        p.elapsed = self.clock()
        save_error: Optional[TrainingError] = None
        saved_now = self.last_saved is not None and self.last_saved.name.endswith(f"{p.step:09d}.ckpt")
        if main and p.step > 0 and stopped_by != "nonfinite" and not saved_now:
            try:
                self.last_saved = _save_or_warn(self.saver.timed(self.checkpoint, final=True), self.last_saved,
                                                self.say, final=True)
            except TrainingError as e:
                save_error, stopped_by = e, "save_failed"
        if main and p.step > 0 and stopped_by in ("max_steps", "max_time"):
            val = self.validator(self.model)
        summary = {"steps": p.step, "train_seconds": p.elapsed, "rays_per_second": p.rays_seen / max(p.elapsed, 1e-9),
                   "steps_per_second": p.step / max(p.elapsed, 1e-9),
                   "precision": self.cfg.model.ngp.precision if self.cfg.model.field_type == "ngp" else "fp32",
                   "mlp_kernel": self.mlp_kernel,
                   "final_val_psnr": val.get("psnr"), "final_val_samples_per_ray": val.get("samples_per_ray"),
                   "device": str(self.device), "stopped_by": stopped_by, "skipped_steps": p.skipped_steps,
                   "checkpoint": str(self.last_saved) if self.last_saved else None,
                   "world_size": self.world.world_size, "huge_pages": self.huge_pages["in_use"],
                   **self.saver.summary()}
        self.log.line({"summary": summary})
        if main:
            write_json(self.run_dir / "train_summary.json", summary)
        self.log.close()
        return summary, save_error

    def _report(self, stopped_by: str, streak: int, summary: dict) -> None:
        p, saved = self.progress, self.last_saved
        if stopped_by == "nonfinite":
            raise TrainingError(f"{self.run_dir}: stopped at step {p.step} after {streak} non-finite losses or "
                                f"gradients in a row; the last good checkpoint is "
                                f"{saved.name if saved else 'none (no step was saved)'}")
        if stopped_by in exit_codes.BY_SIGNAL:
            self.say(f"{stopped_by}: stopped at step {p.step}; saved {saved}. Continue with: "
                     f"ppo-nerf train --resume {self.run_dir}")
        elif not self.quiet:
            print(f"trained {p.step} steps in {p.elapsed:.1f} s; val PSNR {summary['final_val_psnr']:.2f} dB at "
                  f"{summary['final_val_samples_per_ray']:.1f} samples/ray; saved {saved} (checkpoints took "
                  f"{summary['checkpoint_seconds']:.1f} s, {100 * summary['checkpoint_share']:.1f} % of the training)")


def _gradient_max_abs(optimizer: torch.optim.Optimizer) -> torch.Tensor:
    """The largest gradient magnitude, () float64 (inf or nan where any gradient is not finite): one
    min-and-max reduction per tensor, a single read of the gradients (Adam's step reads them three times).

    ``aminmax``, not the inf-norm: on the CPU ``_foreach_norm(grads, inf)`` takes 22 ms over the hash
    table's 12 M gradients where ``aminmax`` takes 1.9 (docs/hash_grid.md, "The grid's kernels in
    vector lanes");
    both return NaN where any element is NaN."""
    grads = [q.grad for g in optimizer.param_groups for q in g["params"] if q.grad is not None and q.grad.numel()]
    if not grads:
        return torch.zeros((), dtype=torch.float64, device=optimizer.param_groups[0]["params"][0].device)
    ends = torch.stack([e.float() for g in grads for e in torch.aminmax(g)])  # (2 * tensors,) min, max
    return ends.abs().max().double()


def _host_values(hooks: dict) -> dict:
    """The hooks' tensor values read to the host in one ``tolist`` (one sync for the whole log line)."""
    names = [k for k, v in hooks.items() if isinstance(v, torch.Tensor)]
    if not names:
        return dict(hooks)
    values = torch.stack([hooks[k].detach().double().reshape(()) for k in names]).tolist()
    return {**hooks, **dict(zip(names, values))}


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
