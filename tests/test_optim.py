"""The field's optimiser and learning-rate schedule (engine/optim.py), and the one MLP builder."""

import pytest
import torch

from ppo_nerf.configs import preset
from ppo_nerf.adam import adam
from ppo_nerf.engine.optim import budget_progress, lr_scale, make_optimizer, set_lr
from ppo_nerf.mlp import mlp
from ppo_nerf.pipeline import build_model

AABB = torch.tensor([[-1.5] * 3, [1.5] * 3])


def test_optimizer_groups_come_from_the_model():
    cfg = preset("ngp-occ")
    cfg.model.ngp.grid.log2_hashmap_size = 12
    model = build_model(cfg, AABB)
    opt = make_optimizer(model, cfg.train)
    groups = {g["name"]: g for g in opt.param_groups}
    assert set(groups) == {"grid", "mlp"}
    assert groups["grid"]["weight_decay"] == 0.0 and groups["mlp"]["weight_decay"] == cfg.train.weight_decay_mlp
    assert groups["grid"]["eps"] == cfg.train.adam_eps == 1e-15
    assert opt.defaults["fused"] is True
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == sum(p.numel() for p in model.parameters())


def test_adam_falls_back_where_fused_is_unsupported():
    p = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
    assert adam([p]).defaults["fused"] is True
    assert adam([p], foreach=True).defaults.get("fused") in (None, False)


def test_adam_falls_back_where_this_torch_has_no_fused_step(monkeypatch):
    """torch 2.3 has no fused Adam on the CPU (README: any torch >= 2.3): simulated by an Adam that
    refuses ``fused=True`` as 2.3's does, the optimiser is the default one and still steps."""
    from ppo_nerf import adam as optim

    real = torch.optim.Adam

    class NoFusedAdam(real):
        def __init__(self, params, *args, fused=None, **kwargs):
            if fused:
                raise RuntimeError("`fused=True` requires all the params to be floating point Tensors of "
                                   "supported devices: ['cuda', 'xpu', 'privateuseone']")
            super().__init__(params, *args, fused=fused, **kwargs)

    monkeypatch.setattr(torch.optim, "Adam", NoFusedAdam)
    optim.fused_adam_works.cache_clear()
    try:
        p = torch.nn.Parameter(torch.ones(4))
        opt = adam([p], lr=0.1)
        assert not opt.defaults.get("fused")
        p.grad = torch.ones(4)
        opt.step()
        assert (p < 1).all()
        model = build_model(preset("ngp-uniform"), AABB)
        assert not make_optimizer(model, preset("ngp-uniform").train).defaults.get("fused")
    finally:
        optim.fused_adam_works.cache_clear()  # the real torch's answer for the tests after this one
    monkeypatch.undo()
    assert adam([torch.nn.Parameter(torch.ones(4))]).defaults["fused"] is True


def test_schedule_warms_up_then_decays_to_the_final_factor():
    tc = preset("ngp-occ").train
    tc.max_steps = 1000
    assert lr_scale(0, 0.0, tc) == pytest.approx(0.1)
    assert lr_scale(100, 0.1, tc) == pytest.approx(tc.lr_final_factor ** 0.1)
    assert lr_scale(1000, 1.0, tc) == pytest.approx(tc.lr_final_factor)
    assert budget_progress(500, 0.0, tc) == 0.5
    tc.max_time = 10.0
    assert budget_progress(10, 7.5, tc) == 0.75 and budget_progress(10, 99.0, tc) == 1.0
    opt = make_optimizer(build_model(preset("ngp-uniform"), AABB), tc)
    set_lr(opt, 0.5)
    assert all(g["lr"] == pytest.approx(0.5 * tc.lr) for g in opt.param_groups)


def test_mlp_default_and_orthogonal_initialisation():
    torch.manual_seed(0)
    plain = mlp(8, 16, 2, 4)
    assert [type(m).__name__ for m in plain] == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert plain[0].bias.abs().sum() > 0  # PyTorch's default: uniform biases
    ortho = mlp(8, 16, 2, 4, out_gain=0.01)
    for lin, gain in ((ortho[0], 2 ** 0.5), (ortho[2], 2 ** 0.5), (ortho[4], 0.01)):
        w = lin.weight  # (out, in): rows orthogonal where out <= in, columns where out > in
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        assert torch.allclose(gram, gain ** 2 * torch.eye(gram.shape[0]), atol=1e-5)
        assert lin.bias.abs().sum() == 0
