"""Dataclass configs (a docstring per field) and the named presets.

A run's whole config is saved as plain JSON (``RUN/config.json``) and read back with
``config_from_dict``; nothing is pickled.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Optional

from ppo_nerf.choices import Choices
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.fields.nerf import NeRFFieldConfig
from ppo_nerf.fields.ngp import NGPFieldConfig
from ppo_nerf.rl.ppo import PPOConfig
from ppo_nerf.samplers.hierarchical import HierarchicalSamplerConfig
from ppo_nerf.samplers.occupancy import OccupancyGridConfig
from ppo_nerf.samplers.ppo import PPOSamplerConfig
from ppo_nerf.samplers.proposal import ProposalSamplerConfig
from ppo_nerf.samplers.uniform import UniformSamplerConfig
from ppo_nerf.sizes import AUTO, Size


@dataclass
class SamplerConfig(Choices):
    """Which sampler a model uses, and the settings of each kind (only the chosen one's matter)."""

    kind: Literal["uniform", "occupancy", "hierarchical", "proposal", "ppo"] = "occupancy"
    """Which sampler: "uniform", "occupancy", "hierarchical" (original NeRF), "proposal" (mip-NeRF
    360's proposal networks) or "ppo"."""
    uniform: UniformSamplerConfig = field(default_factory=UniformSamplerConfig)
    """Settings of the uniform sampler."""
    occupancy: OccupancyGridConfig = field(default_factory=OccupancyGridConfig)
    """Settings of the occupancy-grid sampler."""
    hierarchical: HierarchicalSamplerConfig = field(default_factory=HierarchicalSamplerConfig)
    """Settings of the original NeRF's coarse-to-fine sampler."""
    ppo: PPOSamplerConfig = field(default_factory=PPOSamplerConfig)
    """Settings of the PPO sampling agent."""
    proposal: ProposalSamplerConfig = field(default_factory=ProposalSamplerConfig)
    """Settings of the proposal-network sampler."""


@dataclass
class ModelConfig(Choices):
    """The field and the sampler of a model."""

    field_type: Literal["ngp", "nerf"] = "ngp"
    """Scene representation: "ngp" (hash grid + tiny MLPs) or "nerf" (positional encoding + 8x256 MLP)."""
    ngp: NGPFieldConfig = field(default_factory=NGPFieldConfig)
    """Settings of the hash-grid field."""
    nerf: NeRFFieldConfig = field(default_factory=NeRFFieldConfig)
    """Settings of the original NeRF field (used for both its coarse and fine networks)."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """How intervals along each ray are chosen."""
    auto_max_resolution: bool = True
    """Set the hash grid's N_max from the scene (image resolution and camera distance)."""
    unbounded: Optional[bool] = None
    """Contract the space around the scene (mip-NeRF 360) and march rays to a far plane, for real
    captures and rooms; None chooses from the data at training time (unbounded where the instant-ngp
    ``aabb_scale`` is above 1, the inner box then the scale-1 box) and saves the choice."""


STEPS_TIME_DECIDES = 10 ** 9
"""``max_steps`` of a run that only its time budget ends (``TrainConfig.budget_by_time``)."""


@dataclass
class TrainConfig:
    """The optimisation: budget, learning rate and its schedule, batch sizing, logging, checkpoints."""

    max_steps: int = 20000
    """Stop after this many optimisation steps."""
    max_time: Optional[float] = None
    """Stop after this many wall-clock seconds (training, grid updates and validation included), then save."""
    lr: float = 1e-2
    """Adam learning rate of the hash tables and MLPs (Instant-NGP: 1e-2)."""
    lr_final_factor: float = 0.03
    """The learning rate decays exponentially to lr * this factor over the run's step or time budget."""
    adam_eps: float = 1e-15
    """Adam epsilon (1e-15 as in Instant-NGP: hash entries get rare, tiny gradients)."""
    adam_betas: tuple = (0.9, 0.99)
    """Adam betas."""
    weight_decay_mlp: float = 1e-6
    """L2 weight decay on the MLPs only (never on the hash tables)."""
    target_samples_per_step: Size = AUTO
    """The ray batch is resized every step so that the field sees about this many samples; "auto"
    (resolved when training starts and saved): 2^16 on a CPU (2^15 for the nerf field), 2^18 on
    CUDA (sizes.py)."""
    initial_rays: int = 1024
    """Rays in the first batch."""
    min_rays: int = 256
    """Smallest ray batch."""
    max_rays: Size = AUTO
    """Largest ray batch; "auto" (resolved when training starts and saved): 2^14 on a CPU (4096 for
    the nerf field), 2^18 on CUDA (4096 for the nerf field, the paper's batch)."""
    random_background: bool = True
    """Composite training images on a random colour per ray, so the field must learn empty space
    as transparent (evaluation always uses the dataset's background, white for synthetic scenes)."""
    log_every: int = 50
    """Steps between TensorBoard scalars and progress-bar refreshes."""
    val_every_seconds: float = 30.0
    """Wall-clock seconds between renders of one validation view (PSNR against time)."""
    checkpoint_every: int = 2000
    """Steps between checkpoints (0: none by step; the final step is always saved)."""
    checkpoint_seconds: float = 60.0
    """Seconds of training between checkpoints as well (0: none by time): what a SIGKILL can lose."""
    keep_checkpoints: int = 2
    """Older checkpoints beyond this many are deleted."""
    keep_every: int = 0
    """Checkpoints at multiples of this step are kept beyond ``keep_checkpoints`` (0: none pinned)."""
    max_nonfinite_steps: int = 20
    """A non-finite loss or gradient skips that step's update; this many in a row stop the run."""
    depth_loss: float = 0.0
    """Weight of the depth loss (losses.line_of_sight_loss) on rays through pixels of known depth:
    the sparse depth maps process-data writes from COLMAP's points (0: off, and no depth is read)."""
    distortion_loss: float = 0.0
    """Weight of mip-NeRF 360's distortion loss (losses.packed_distortion_loss) on every training
    ray's samples, in the ray's normalised distance: it pulls each ray's weight into one compact
    peak, against floaters and smears along the view (0: off). On ngp-prop it comes on top of the
    proposal sampler's own (``model.sampler.proposal.distortion_weight``)."""
    chroma_loss: float = 0.0
    """Extra weight on each training pixel's colour error with its grey part taken out
    (losses.chroma_loss: the error minus its mean over R, G, B): 0 is the plain mean squared
    error; W weighs hue and saturation errors 1 + W times the brightness error (0: off)."""
    depth_rays: int = 512
    """Rays of known depth added to each step's batch when ``depth_loss`` is on."""
    depth_margin: float = 0.03
    """Share of the known depth, in front and behind, that the ray's weight may fall within."""
    render_chunk: Size = AUTO
    """Rays per chunk when rendering whole images (speed and memory only, never the image);
    "auto" stays "auto" in config.json and means the rendering process's device: 4096 on a CPU,
    2^18 on CUDA (2^14 for the nerf field; sizes.py)."""

    def budget_by_time(self, seconds: float) -> None:
        """Train for ``seconds`` of wall-clock time, whatever the step count: the step budget is set
        past any run's reach (``STEPS_TIME_DECIDES``)."""
        self.max_steps, self.max_time = STEPS_TIME_DECIDES, seconds


@dataclass
class RunConfig:
    """A whole run, as saved in ``RUN/config.json``: data, seed, device, model and training."""

    method: str = "ngp-occ"
    """The preset this run started from."""
    data: str = ""
    """Dataset folder."""
    downscale: int = 1
    """Integer image downscale factor applied to the dataset."""
    seed: int = 0
    """Random seed of torch (rays, jitter, initialisation)."""
    device: str = "auto"
    """auto (CUDA where available), cpu or cuda."""
    background: tuple = (1.0, 1.0, 1.0)
    """Background colour images are composited on for evaluation (white on synthetic scenes)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Field and sampler."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation."""
    sessions: tuple = ()
    """Each time training ran in this run folder: the first start and every ``--resume``, with the
    step it started from, the budget it had and when (written by the trainer)."""


def _ngp_occ() -> RunConfig:
    return RunConfig(method="ngp-occ", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="occupancy")))


def _ngp_uniform() -> RunConfig:
    return RunConfig(method="ngp-uniform", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="uniform")))


def _ngp_prop() -> RunConfig:
    """The hash-grid field sampled by proposal networks (mip-NeRF 360, nerfacto), with the distortion
    loss: a learned sampler for real captures, where the occupancy grid keeps too much space."""
    return RunConfig(method="ngp-prop", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="proposal")))


def _ngp_capture() -> RunConfig:
    """The default for real captures (unbounded scenes): ngp-occ with the depth loss on the sparse
    depth maps process-data writes from COLMAP's points and the hash levels opened coarse to fine
    over half the budget (docs/captures.md: what each buys on buddha and on the registered room),
    and a learning rate that decays to 0.3x its start, not 0.03x: a capture's colour forms late,
    after the finest levels open, and at 0.03x the rate had died by then, so the room rendered grey
    on three seeds of five; at 0.3x it kept its colour on all five, and buddha moved within a
    seed's spread.
    The chroma loss is not on: it kept the stand-in room in colour, and on buddha it cost 0.4 to
    0.7 dB on two seeds and 4.4 to 5.7 on a third, where it hid the Buddha from the nearest photo."""
    cfg = RunConfig(method="ngp-capture", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="occupancy")))
    cfg.train.depth_loss = 0.1
    cfg.model.ngp.coarse_to_fine = 0.5
    cfg.train.lr_final_factor = 0.3
    return cfg


def _nerf() -> RunConfig:
    # Mildenhall et al.: Adam 5e-4 decaying to 5e-5, 4096 rays of 64 + 128 samples (fewer on a CPU:
    # the batch follows the samples-per-step target like every preset; sizes.py has its "auto"s).
    return RunConfig(
        method="nerf",
        model=ModelConfig(field_type="nerf", sampler=SamplerConfig(kind="hierarchical")),
        train=TrainConfig(lr=5e-4, lr_final_factor=0.1, adam_eps=1e-7, adam_betas=(0.9, 0.999),
                          weight_decay_mlp=0.0, initial_rays=128, min_rays=64, checkpoint_every=5000),
    )


def _ppo_nerf() -> RunConfig:
    """This project's PPO-NeRF: the paper's agent with the additive reward, per-bit counterfactual
    advantages and the occupancy grid in the state (see docs/ppo.md for the study behind it)."""
    return RunConfig(method="ppo-nerf", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="ppo")))


def _ppo_capture() -> RunConfig:
    """ppo-nerf for real captures: its agent with what ngp-capture adds for them (the depth loss,
    coarse-to-fine levels, the learning rate's slower decay: without it the room rendered grey on
    three runs of three), and early termination at inference and on the policy's
    training rays: on the registered room, without it, those rays took 35-40 samples where the
    grid's take 8-11, the step a quarter of the rays, and the field 0.7-1.8 dB less (two seeds, both
    with the chroma loss 3: without it this preset rendered the room grey on seed 0; docs/captures.md)."""
    cfg = _ppo_nerf()
    cfg.method = "ppo-capture"
    capture = _ngp_capture()
    cfg.train.depth_loss = capture.train.depth_loss
    cfg.model.ngp.coarse_to_fine = capture.model.ngp.coarse_to_fine
    cfg.train.lr_final_factor = capture.train.lr_final_factor
    cfg.model.sampler.ppo.early_termination = capture.model.sampler.occupancy.early_termination
    return cfg


def _ppo_nerf_paper() -> RunConfig:
    """What the paper states: state = Fourier(origin, L=10) + Fourier(direction, L=4), Eq. 1 with
    alpha=1000, beta=10, advantage R - V(s), the field trained on the sampled action; plus what any
    PPO needs (the ray-level advantages centred and normalised, the critic on standardised returns,
    actor and critic clipped apart) and this project's loop (exploration rays on uniform samples,
    per-bit clipping, every interval of 1024 rollout rays evaluated). docs/ppo.md lists each."""
    ppo = PPOSamplerConfig(occupancy_state="none", occupancy_gate=False, explore_sampler="uniform",
                           reward="paper", advantage="ray", field_mask="sampled", threshold=0.5, update_every=1,
                           ppo=PPOConfig(center_advantages=True, normalize_returns=True, separate_clip=True))
    return RunConfig(method="ppo-nerf-paper", model=ModelConfig(field_type="ngp", sampler=SamplerConfig(kind="ppo", ppo=ppo)))


PRESETS = {"ngp-occ": _ngp_occ, "ngp-uniform": _ngp_uniform, "ngp-prop": _ngp_prop, "ngp-capture": _ngp_capture,
           "nerf": _nerf, "ppo-nerf": _ppo_nerf, "ppo-capture": _ppo_capture, "ppo-nerf-paper": _ppo_nerf_paper}


def preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise PPONeRFError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


def config_to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (nested) dataclass from plain JSON data; unknown keys are an error."""
    if not isinstance(data, dict):
        raise PPONeRFError(f"expected an object for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise PPONeRFError(f"unknown {cls.__name__} keys: {', '.join(sorted(unknown))}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = config_from_dict(hint, value)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)
