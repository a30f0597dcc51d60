"""The hash grid's coarse-to-fine schedule (NGPFieldConfig.coarse_to_fine)."""

import dataclasses

import torch

from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig, level_weights
from ppo_nerf.space import SceneSpace

SPACE = SceneSpace(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))


def _cfg(**kw) -> NGPFieldConfig:
    grid = HashGridConfig(n_levels=8, log2_hashmap_size=12, max_resolution=128, backend="torch")
    return NGPFieldConfig(grid=grid, precision="fp32", mlp_backend="torch", **kw)


def test_schedule_opens_the_levels_in_turn():
    cfg = _cfg(coarse_to_fine=0.5, coarse_to_fine_levels=3)
    assert level_weights(cfg, 0.0).tolist() == [1, 1, 1, 0, 0, 0, 0, 0]
    assert level_weights(cfg, 0.5).tolist() == [1.0] * 8 == level_weights(cfg, 0.9).tolist()
    mid = level_weights(cfg, 0.25)  # 3 + 0.5 * 5 = 5.5 levels open
    torch.testing.assert_close(mid, torch.tensor([1, 1, 1, 1, 1, 0.5, 0, 0]))
    ws = [level_weights(cfg, p) for p in torch.linspace(0, 1, 21).tolist()]
    assert all(torch.all(b >= a) for a, b in zip(ws, ws[1:]))
    assert level_weights(_cfg(), 0.0).tolist() == [1.0] * 8  # off: every level


def test_closed_levels_do_not_reach_the_density():
    torch.manual_seed(0)
    field = NGPField(_cfg(coarse_to_fine=0.5, coarse_to_fine_levels=3), SPACE)
    field.open_levels(0.0)
    x = torch.rand(256, 3) * 2 - 1
    before = field.density(x)
    lay = field.encoding.layout
    with torch.no_grad():  # the fine levels' entries changed: nothing changes while they are closed
        field.encoding.params[lay.offsets[3]:] += torch.randn_like(field.encoding.params[lay.offsets[3]:])
    torch.testing.assert_close(field.density(x), before)
    field.open_levels(0.5)
    assert not torch.allclose(field.density(x), before)


def test_the_exported_table_folds_the_level_weights_in():
    torch.manual_seed(1)
    field = NGPField(_cfg(coarse_to_fine=0.5, coarse_to_fine_levels=2), SPACE)
    with torch.no_grad():
        field.encoding.params.normal_(0, 0.1)
    field.open_levels(0.2)  # part of the way: some levels half open
    plain = NGPField(dataclasses.replace(field.cfg, coarse_to_fine=0.0), SPACE)
    state = {k: v for k, v in field.state_dict().items() if k != "level_weights"}
    plain.load_state_dict(state)
    with torch.no_grad():
        plain.encoding.params.copy_(field.encoding_table())
    x, d = torch.rand(128, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(128, 3), dim=-1)
    for a, b in zip(field(x, d), plain(x, d)):
        torch.testing.assert_close(a, b)
