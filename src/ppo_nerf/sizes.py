"""Sizes chosen per device: the training batch (samples per step, most rays per step) and the
render chunk (rays per chunk when a whole image is rendered).

A CPU wants small batches (time per step, caches); a GPU is idle below some 2^18 samples at a
time. So these ``TrainConfig`` fields may say ``"auto"``, and this module is the one place that
turns ``"auto"`` into a number, once the device is known. A number given in a config (or by a
flag) is never changed, so a run saved with numbers keeps them on ``--resume``, on any device.

- The training sizes change what a run learns: training resolves them when it starts and saves
  the numbers in config.json (``training_sizes``), like ``--precision``.
- The render chunk changes only speed and memory, never the image: an ``"auto"`` chunk stays
  ``"auto"`` in config.json and each process that renders (validation, eval, render, samplers)
  takes its own device's chunk (``render_chunk``); a run trained on a GPU is then evaluated on a
  CPU in CPU-sized chunks rather than in chunks that would not fit there.

On the CPU every ``"auto"`` is what the presets had before the setting existed, so CPU runs are
unchanged bit for bit.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Union

import torch

from ppo_nerf.errors import PPONeRFError

AUTO = "auto"
Size = Union[int, str]
"""A size field's type: a positive number, or ``"auto"`` (this module chooses per device)."""


@dataclass(frozen=True)
class DeviceSizes:
    """What ``"auto"`` means for one kind of field on one kind of device."""

    target_samples_per_step: int
    """Samples the field sees per training step (the ray batch is resized to keep it so)."""
    max_rays: int
    """Largest ray batch of a training step."""
    render_chunk: int
    """Rays per chunk when rendering a whole image."""


_TABLE = {
    # Today's CPU values (Instant-NGP's 2^18 samples per step is too slow a step on a CPU).
    ("ngp", "cpu"): DeviceSizes(target_samples_per_step=1 << 16, max_rays=1 << 14, render_chunk=4096),
    ("nerf", "cpu"): DeviceSizes(target_samples_per_step=1 << 15, max_rays=4096, render_chunk=4096),
    # Instant-NGP's 2^18 samples per step; a render chunk of 2^18 rays is at most 2^18 x 192
    # samples (the uniform sampler), some 25 GB at the peak: lower it with --render-chunk on a
    # smaller card.
    ("ngp", "cuda"): DeviceSizes(target_samples_per_step=1 << 18, max_rays=1 << 18, render_chunk=1 << 18),
    # Mildenhall et al.: 4096 rays per step; 192 samples per ray through an 8x256 MLP make 2^14 rays
    # a chunk of some 3 GB per activation.
    ("nerf", "cuda"): DeviceSizes(target_samples_per_step=1 << 18, max_rays=4096, render_chunk=1 << 14),
}


def auto_sizes(field_type: str, device: torch.device) -> DeviceSizes:
    """What ``"auto"`` means for ``field_type`` ("ngp" or "nerf") on ``device``: CUDA's sizes on a
    GPU, the CPU's on anything else (the CPU's are the safe ones)."""
    kind = "cuda" if torch.device(device).type == "cuda" else "cpu"
    key = (field_type if field_type in ("ngp", "nerf") else "ngp", kind)
    return _TABLE[key]


def check_size(name: str, value: Size) -> Size:
    """``value`` if it is a positive integer or ``"auto"``; else a one-line error naming ``name``."""
    if value == AUTO or (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        return value
    raise PPONeRFError(f"train.{name} {value!r}: expected a positive integer or \"auto\"")


def training_sizes(cfg, device: torch.device):
    """A copy of the run config ``cfg`` with its ``"auto"`` training sizes (samples per step, most
    rays per step) as numbers for ``device``; numbers already there are kept. The render chunk is
    left as it is (``render_chunk`` chooses it where a process renders)."""
    cfg = copy.deepcopy(cfg)
    sizes = auto_sizes(cfg.model.field_type, device)
    tc = cfg.train
    for name in ("target_samples_per_step", "max_rays"):
        if check_size(name, getattr(tc, name)) == AUTO:
            setattr(tc, name, getattr(sizes, name))
    check_size("render_chunk", tc.render_chunk)
    if tc.max_rays < tc.min_rays:
        raise PPONeRFError(f"train.max_rays {tc.max_rays} is below train.min_rays {tc.min_rays}")
    return cfg


def render_chunk(cfg, device: torch.device) -> int:
    """Rays per render chunk of the run config ``cfg`` on ``device``: its number, or the device's
    for ``"auto"``."""
    chunk = check_size("render_chunk", cfg.train.render_chunk)
    return auto_sizes(cfg.model.field_type, device).render_chunk if chunk == AUTO else int(chunk)


def for_device(cfg, device: torch.device, chunk: Size = AUTO):
    """A copy of ``cfg`` with every size a number for a process that renders on ``device``: the
    training sizes (``training_sizes``) and the render chunk, ``chunk`` where it is a number (a
    flag of this command), else the config's own (``render_chunk``). Not saved: config.json keeps
    the run's own render chunk."""
    cfg = training_sizes(cfg, device)
    cfg.train.render_chunk = int(check_size("render_chunk", chunk)) if chunk != AUTO else render_chunk(cfg, device)
    return cfg


def parse_size(text: str) -> Size:
    """A size on the command line: ``auto`` or a positive integer (argparse type)."""
    import argparse

    if text == AUTO:
        return AUTO
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer or auto, got {text}")
    return value
