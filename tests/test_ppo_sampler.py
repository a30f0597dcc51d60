"""The PPO sampler inside the model: masked rendering, training end to end."""

import json

import pytest
import torch

from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.engine.trainer import train
from ppo_nerf.eval.evaluate import evaluate
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
from ppo_nerf.models import NGPModel
from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.samplers.occupancy import OccupancyGrid
from ppo_nerf.samplers.ppo import PPOSampler, RayBins
from ppo_nerf.samplers.ppo_agent import PPOAgent, PPORollout
from ppo_nerf.samplers.ppo_config import PPOSamplerConfig
from ppo_nerf.samplers.uniform import UniformSampler, UniformSamplerConfig
from ppo_nerf.space import SceneSpace

AABB = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])
SPACE = SceneSpace(AABB)


def toy_rays(n=64):
    g = torch.Generator().manual_seed(0)
    o = torch.randn(n, 3, generator=g)
    o = 4 * o / o.norm(dim=-1, keepdim=True)
    d = -o + 0.3 * torch.randn(n, 3, generator=g)
    return make_ray_bundle(o, d / d.norm(dim=-1, keepdim=True), AABB)


def field():
    torch.manual_seed(0)
    f = NGPField(NGPFieldConfig(grid=HashGridConfig(log2_hashmap_size=12, max_resolution=64), density_bias=2.0), SPACE)
    with torch.no_grad():
        f.encoding.params.uniform_(-1, 1)  # a non-trivial scene
    return f


def ppo_model(f, cfg):
    """An NGPModel of ``f`` with the PPO sampler of ``cfg`` (and the grid it reads)."""
    grid = OccupancyGrid(cfg.occupancy, SPACE) if cfg.uses_grid else None
    agent = PPOAgent(cfg, SPACE)
    return NGPModel(SPACE, f, PPOSampler(cfg, agent, grid), grid=grid, agent=agent)


def ppo_sampler_model(f, rate):
    return ppo_model(f, PPOSamplerConfig(occupancy_gate=False, occupancy_state="none", explore_sampler="uniform",
                                         init_rate=rate))


def test_all_ones_mask_equals_unmasked_rendering():
    f = field()
    rays = toy_rays()
    bg = torch.tensor([0.2, 0.3, 0.4])
    ref = NGPModel(SPACE, f, UniformSampler(UniformSamplerConfig())).eval().render_rays(rays, bg)
    out = ppo_sampler_model(f, 1 - 1e-6).eval().render_rays(rays, bg)
    assert torch.allclose(out["rgb"], ref["rgb"], atol=1e-6)
    assert torch.equal(out["samples_per_ray"], ref["samples_per_ray"])
    assert ref["opacity"].mean() > 0.1  # the toy field is not empty


def test_all_zero_mask_gives_background():
    rays = toy_rays()
    bg = torch.tensor([0.2, 0.3, 0.4])
    out = ppo_sampler_model(field(), 1e-6).eval().render_rays(rays, bg)
    assert torch.allclose(out["rgb"], bg.expand(len(rays), 3))
    assert int(out["samples_per_ray"].sum()) == 0


def test_training_mode_samples_and_updates():
    model = ppo_model(field(), PPOSamplerConfig(rollout_rays=32, explore_start=0.5)).train()
    sampler, agent = model.sampler, model.agent
    rays = toy_rays()
    bg = torch.rand(len(rays), 3)
    out = model.training_forward(rays, bg, progress=0.5)
    assert out["samples_per_ray"].sum() > 0
    ro = out["rollout"]
    assert isinstance(ro, PPORollout) and len(ro.rays) == 32
    assert ro.bits.shape == ro.allowed.shape == ro.log_prob.shape == ro.starts.shape == (32, 192)
    assert ro.states.shape == (32, agent.state_dim)
    assert not any(isinstance(v, PPORollout) for part in (sampler, agent) for v in vars(part).values())
    bins = sampler.bins(rays, jitter=False)
    assert isinstance(bins, RayBins) and bins.occupied.shape == bins.grid_alpha.shape == (len(rays), 192)
    before = [p.clone() for p in agent.actor.parameters()]
    stats = agent.update(ro, model.field, torch.rand(len(rays), 3), bg, step=2)
    for key in ("ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl", "ppo/clipfrac",
                "ppo/explained_variance", "ppo/mean_reward", "ppo/samples_per_ray"):
        assert key in stats, key
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters()))
    assert stats["ppo/explore_fraction"] == pytest.approx(0.25)
    assert agent.update(ro, model.field, torch.rand(len(rays), 3), bg, step=3) == {"ppo/explore_fraction": 0.25}  # update_every 2: no update


def test_policy_rays_train_with_the_early_termination_inference_uses():
    """With ``early_termination`` set, the policy's training rays drop what lies behind an opaque
    surface, as the inference mask does; without it they keep the mask. Same rays, same draws."""
    def train_mask(et):
        cfg = PPOSamplerConfig(occupancy_gate=False, occupancy_state="none", explore_start=0.0, explore_end=0.0,
                               init_rate=1 - 1e-6, early_termination=et)
        model = ppo_model(field(), cfg).train()
        torch.manual_seed(1)
        samples, _ = model.sampler.sample_train(toy_rays(), model.density_fn, progress=1.0)
        return samples.ray_indices, samples.t_starts

    full, cut = train_mask(0.0), train_mask(1e-2)
    assert len(cut[0]) < 0.8 * len(full[0])  # the toy field is dense: most rays stop early
    by_ray = lambda r, t: {i: sorted(t[r == i].tolist()) for i in r.unique().tolist()}
    full_rays, cut_rays = by_ray(*full), by_ray(*cut)
    for i, ts in cut_rays.items():
        assert ts == full_rays[i][:len(ts)], i  # what is kept is the front of the mask: dropped lies behind


def _leaves(d, prefix=""):
    for k, v in d.items():
        yield from _leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [(prefix + k, v)]


def test_ppo_capture_is_ppo_nerf_with_what_ngp_capture_adds():
    """ppo-capture differs from ppo-nerf in exactly the capture settings, each at ngp-capture's value,
    and in the agent's early termination at inference, at the grid's threshold."""
    from ppo_nerf.configs import config_to_dict, preset

    ppo, cap, ngp_cap = (dict(_leaves(config_to_dict(preset(n)))) for n in ("ppo-nerf", "ppo-capture", "ngp-capture"))
    changed = {k for k in ppo if ppo[k] != cap[k]}
    assert changed == {"method", "train.depth_loss", "model.ngp.coarse_to_fine", "train.lr_final_factor",
                       "model.sampler.ppo.early_termination"}
    for k in changed - {"method", "model.sampler.ppo.early_termination"}:
        assert cap[k] == ngp_cap[k] != 0, k
    assert cap["model.sampler.ppo.early_termination"] == ngp_cap["model.sampler.occupancy.early_termination"] > 0


@pytest.mark.parametrize("name", ["ppo-nerf", "ppo-capture", "ppo-nerf-paper"])
def test_ppo_presets_train_a_few_steps(tiny_scene, tmp_path, name, small_config):
    cfg = small_config(name, tiny_scene, 3, **{"model.sampler.ppo.rollout_rays": 64,
                                                "train.target_samples_per_step": 1 << 12, "train.initial_rays": 64})
    summary = train(cfg, tmp_path / name, quiet=True)
    assert summary["steps"] == 3


GATE_MARGIN_DB = 0.5
"""How much PSNR the learned mask may lose against the gate alone on the same field (it skips intervals the
grid calls occupied: some of them cost a little colour)."""


def test_short_ppo_run_learns_a_mask_sparser_than_its_gate(tiny_scene, tmp_path, small_config):
    """The agent learns: on its own field, its greedy mask keeps clearly fewer intervals than the gate alone
    (the mask of an untrained policy), at most GATE_MARGIN_DB lower. A flipped advantage sign, a reward that
    pays for samples or a policy that never moves fails here."""
    from ppo_nerf.eval.fronts import SweepConfig, compare_samplers

    # a dearer interval than the preset's 3/192: on this small scene the gate leaves little to skip
    cfg = small_config("ppo-nerf", tiny_scene, 300, **{"train.log_every": 50, "model.sampler.ppo.cost": 10.0})
    train(cfg, tmp_path / "run", quiet=True)
    report = evaluate(tmp_path / "run", tmp_path / "eval.json", device="cpu", quiet=True, save_images=False)
    res = report["results"]
    assert res["samples_per_ray"] < 0.5 * 192, res
    assert res["psnr"] > 18.0, res
    log = [json.loads(l) for l in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert any("ppo/approx_kl" in r for r in log)
    sweep = SweepConfig(early_terminations=(), rule_taus=(), rule_epsilons=(),
                        policy_thresholds=(cfg.model.sampler.ppo.threshold,), ungated_thresholds=())
    points = compare_samplers(tmp_path / "run", tmp_path / "fronts", device="cpu", sweep=sweep, plot=False,
                              print_fn=lambda *a: None)["points"]
    gate = next(p for p in points if p["sampler"] == "gate")
    policy = next(p for p in points if p["sampler"] == "policy" and p["setting"]["early_termination"] == 0.0)
    print(f"gate {gate['psnr']:.2f} dB at {gate['samples_per_ray']:.2f}; policy {policy['psnr']:.2f} dB at "
          f"{policy['samples_per_ray']:.2f} samples/ray")
    assert policy["samples_per_ray"] <= 0.8 * gate["samples_per_ray"], (policy, gate)
    assert policy["psnr"] >= gate["psnr"] - GATE_MARGIN_DB, (policy, gate)
