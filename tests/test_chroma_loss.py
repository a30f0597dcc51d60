"""The chroma loss (``train.chroma_loss``): the colour error with its grey part taken out, against a
per-pixel loop, and the training step that adds it."""

import torch

from ppo_nerf.engine.distributed import FieldStep
from ppo_nerf.losses import chroma_loss


def _brute(rgb, target):
    total = 0.0
    for p in range(len(rgb)):
        e = [float(rgb[p, c] - target[p, c]) for c in range(3)]
        grey = sum(e) / 3
        total += sum((x - grey) ** 2 for x in e) / 3
    return total / len(rgb)


def test_chroma_loss_matches_a_loop_and_splits_the_mse():
    g = torch.Generator().manual_seed(0)
    rgb, target = torch.rand(17, 3, generator=g), torch.rand(17, 3, generator=g)
    c = chroma_loss(rgb, target)
    assert abs(float(c) - _brute(rgb, target)) < 1e-6
    # the mean squared error is its grey part's plus this one
    grey = ((rgb - target).mean(-1) ** 2).mean()
    torch.testing.assert_close(torch.mean((rgb - target) ** 2), grey + c)


def test_a_brightness_error_has_no_chroma_loss_and_a_hue_error_has_all_of_it():
    target = torch.full((4, 3), 0.5)
    assert float(chroma_loss(target + 0.2, target)) < 1e-12  # brighter, same hue
    red = target + torch.tensor([0.2, -0.1, -0.1])  # the same brightness, redder
    torch.testing.assert_close(chroma_loss(red, target), torch.mean((red - target) ** 2))


def test_the_training_step_adds_the_weighted_chroma_loss():
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(5, 3, generator=g, requires_grad=True)
    target = torch.rand(5, 3, generator=g)

    class Fixed(torch.nn.Module):  # a model whose forward is these colours
        def training_forward(self, rays, background, progress):
            return {"rgb": rgb, "weights": torch.zeros(0)}

        def training_loss(self, out, target):
            return torch.mean((out["rgb"] - target) ** 2)

    param = torch.nn.Parameter(torch.zeros(1))
    plain, _ = FieldStep(Fixed(), [param])(None, None, target, 0.0)
    weighted, _ = FieldStep(Fixed(), [param], chroma=3.0)(None, None, target, 0.0)
    torch.testing.assert_close(weighted, plain + 3.0 * chroma_loss(rgb, target))
