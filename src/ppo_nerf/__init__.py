"""PPO-NeRF: an Instant-NGP hash-grid NeRF with a PPO-trained adaptive sampler."""

__version__ = "0.1.0"
