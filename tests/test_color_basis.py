"""The colour MLP's output axes (``model.ngp.color_basis``): "opponent" is an orthonormal turn of RGB
that changes how Adam steps the colour MLP's last layer, never which colours a field can make; the
web bundle gets the turn folded into that layer, so its format and the viewer do not change."""

import pytest
import torch

from ppo_nerf.configs import ModelConfig, RunConfig, SamplerConfig
from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.encodings.spherical_harmonics import sh_encode
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig, color_basis
from ppo_nerf.pipeline import build_model
from ppo_nerf.space import SceneSpace
from ppo_nerf.web.model_state import bundle_config, bundle_state


def _field(basis: str, appearance_dim: int = 0, seed: int = 0) -> NGPField:
    torch.manual_seed(seed)
    space = SceneSpace(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    cfg = NGPFieldConfig(grid=HashGridConfig(log2_hashmap_size=12, max_resolution=64), precision="fp32",
                         color_basis=basis, appearance_dim=appearance_dim, appearance_images=3 if appearance_dim else 0)
    field = NGPField(cfg, space)
    if field.appearance is not None:
        torch.nn.init.normal_(field.appearance.weight, std=0.5)
    return field


def _points(n_rays: int = 8, per_ray: int = 4):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(n_rays * per_ray, 3, generator=g) * 1.6 - 0.8  # (N, 3)
    d = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=g), dim=-1)  # (R, 3)
    return x, d, torch.arange(n_rays).repeat_interleave(per_ray)


def test_the_opponent_axes_are_orthonormal_luminance_first():
    b = color_basis("opponent")
    assert torch.allclose(b @ b.t(), torch.eye(3), atol=1e-6)
    assert torch.allclose(b[0], torch.full((3,), 3 ** -0.5))  # a luminance logit moves r, g, b alike
    assert torch.allclose(b[1:].sum(1), torch.zeros(2), atol=1e-6)  # the chroma axes keep the grey level
    assert color_basis("rgb") is None
    with pytest.raises(ValueError, match="color_basis"):
        color_basis("hsv")


@torch.no_grad()
def test_an_opponent_field_is_the_rgb_field_with_its_last_layer_turned():
    opp, rgb = _field("opponent"), _field("rgb")
    rgb.load_state_dict(opp.state_dict())  # the basis is not in the state: same keys, same weights
    b = color_basis("opponent")
    rgb.color_mlp[-1].weight.copy_(b.t() @ opp.color_mlp[-1].weight)
    rgb.color_mlp[-1].bias.copy_(b.t() @ opp.color_mlp[-1].bias)
    x, d, ri = _points()
    s0, c0 = opp(x, d, ri)
    s1, c1 = rgb(x, d, ri)
    assert torch.equal(s0, s1)
    assert torch.allclose(c0, c1, atol=1e-6)


@pytest.mark.parametrize("appearance_dim", [0, 4])
@torch.no_grad()
def test_the_folded_colour_mlp_gives_rgb(appearance_dim):
    field = _field("opponent", appearance_dim)
    x, d, ri = _points()
    _, rgb = field(x, d, ri)  # no camera indices: the mean code
    _, geo = field._geometry(x)
    folded = field.color_mlp_folded()
    assert folded is not field.color_mlp
    assert torch.allclose(torch.sigmoid(folded(torch.cat([sh_encode(d, field.cfg.sh_degree)[ri], geo], -1))), rgb, atol=1e-6)


def test_a_chroma_error_moves_only_the_chroma_rows():
    # A grey field (every output 0.5) asked for a little red: on RGB axes the error moves all three
    # rows of the last layer, on opponent axes the luminance row is left alone.
    grads = {}
    for basis in ("rgb", "opponent"):
        field = _field(basis)
        with torch.no_grad():
            field.color_mlp[-1].weight.zero_()
            field.color_mlp[-1].bias.zero_()
        x, d, ri = _points()
        _, rgb = field(x, d, ri)
        ((rgb - (0.5 + torch.tensor([0.02, -0.01, -0.01]))) ** 2).mean().backward()
        grads[basis] = field.color_mlp[-1].bias.grad  # (3,)
    assert (grads["rgb"].abs() > 1e-4).all()
    assert abs(float(grads["opponent"][0])) < 1e-7 and float(grads["opponent"][1:].abs().max()) > 1e-4


def test_the_bundle_holds_rgb_weights():
    cfg = RunConfig(model=ModelConfig(field_type="ngp", ngp=NGPFieldConfig(
        grid=HashGridConfig(log2_hashmap_size=12, max_resolution=64), precision="fp32", color_basis="opponent"),
        sampler=SamplerConfig(kind="occupancy"), auto_max_resolution=False))
    torch.manual_seed(0)
    model = build_model(cfg, torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    grid = model.grid
    plain = build_model(RunConfig(model=bundle_config(model, grid)), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    assert plain.field.cfg.color_basis == "rgb"
    state = bundle_state(model, grid)
    plain.field.load_state_dict({k[len("field."):]: v for k, v in state.items() if k.startswith("field.")})
    x, d, ri = _points()
    with torch.no_grad():
        assert torch.allclose(plain.field(x, d, ri)[1], model.field(x, d, ri)[1], atol=1e-6)
