"""How much of the baked bundle's loss is its diffuse colour, and how much its voxels? The trained field
rendered as it is, and again with each sample's colour replaced by the one the baker gives a voxel
(the mean over the training cameras' directions, weighted by their cosine with the density gradient:
web/bake.py) but at the sample's own point, with the field's own density: no voxels, no quantization.

    python benchmarks/baked_diffuse_bound.py --run RUN [--max-views 10] [--directions 16] [--colour mean sh1] --output JSON

The diffuse render's PSNR is the most a baked bundle of diffuse colour could reach: the field's PSNR
minus it is the cost of diffuse colour, and the rest of the baked bundle's gap is its voxels'.
``--colour sh1`` asks the same of a colour that follows the view: per point, degree-1 spherical
harmonics (4 coefficients a channel) fitted to the same directions by weighted least squares and
read at the ray's own direction, what a PlenOctree-style voxel of 12 values would hold; ``sh1-grey``
the same with the degree-1 part shared by the three channels (a white sheen: 6 values, two RGBA8
texels with the opacity).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view
from ppo_nerf.eval.scene_info import read_scene_info
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bake import FACING_FLOOR, fit_colour, view_directions
from ppo_nerf.web.baked_bundle import training_cameras


class DiffuseField(torch.nn.Module):
    """The field with the baker's colour rule at every sample point (density unchanged)."""

    def __init__(self, field, cameras: torch.Tensor, directions: int, colour: str):
        super().__init__()
        self.field, self.cameras, self.directions, self.colour = field, cameras, directions, colour

    def density(self, x):
        return self.field.density(x)

    def forward(self, x, d, **kw):
        sigma, _ = self.field(x, d, **kw)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.field.density(xg).sum(), xg)
        dirs = view_directions(x, self.cameras, self.directions)  # (P, V, 3)
        w = (dirs * F.normalize(grad, dim=-1)[:, None, :]).sum(-1).clamp_min(0.0) + FACING_FLOOR  # (P, V)
        _, rgb = self.field(x[:, None, :].expand(-1, dirs.shape[1], -1).reshape(-1, 3), dirs.reshape(-1, 3))
        rgb = rgb.view(len(x), -1, 3)
        if self.colour == "mean":
            return sigma, fit_colour(dirs, w, rgb, "diffuse")[0]
        if kw.get("ray_indices") is not None:  # the field's directions are per ray, the samples' by their index
            d = d[kw["ray_indices"]]
        d = F.normalize(d, dim=-1)
        if self.colour == "sh1":
            basis = torch.cat([torch.ones_like(dirs[..., :1]), dirs], -1)  # (P, V, 4): degree-1 SH up to constants
            gram = basis.transpose(1, 2) @ (w[..., None] * basis) + 1e-4 * torch.eye(4)  # (P, 4, 4)
            coeffs = torch.linalg.solve(gram, basis.transpose(1, 2) @ (w[..., None] * rgb))  # (P, 4, 3)
            own = torch.cat([torch.ones_like(d[:, :1]), d], -1)  # (P, 4)
            return sigma, (own[:, None, :] @ coeffs)[:, 0].clamp(0.0, 1.0)
        base, k = fit_colour(dirs, w, rgb, "sh1-grey")  # the baker's own fit
        return sigma, (base + (d * k).sum(-1, keepdim=True)).clamp(0.0, 1.0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--max-views", type=int, default=10)
    p.add_argument("--directions", type=int, default=16, help="training cameras the colour averages over")
    p.add_argument("--colour", nargs="+", default=["mean"], choices=["mean", "sh1", "sh1-grey"])
    p.add_argument("--output", required=True, type=Path)
    a = p.parse_args()
    cfg, model, step, _ = load_run(a.run, torch.device("cpu"))
    # the cameras the baker uses: scene.json's, or for a run from before they were recorded its dataset's
    centres = read_scene_info(a.run).get("camera_centres") or training_cameras(cfg)
    cameras = torch.tensor(centres, dtype=torch.float32)
    data = load_dataset(cfg.data, "test", cfg.downscale)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    gts = data.rgb(bg)
    views = []
    for i in range(min(a.max_views, len(data))):
        field = render_view(model, data.cameras, i, model.space, bg)["rgb"]
        row = {"name": data.names[i], "field_vs_gt": psnr(field, gts[i])}
        trained = model.field
        for colour in a.colour:
            model.field = DiffuseField(trained, cameras, a.directions, colour)
            try:
                rgb = render_view(model, data.cameras, i, model.space, bg, chunk=1024)["rgb"]
            finally:
                model.field = trained
            row[f"{colour}_vs_gt"], row[f"{colour}_vs_field"] = psnr(rgb, gts[i]), psnr(rgb, field)
        views.append(row)
        print(json.dumps(row))
    keys = [k for k in views[0] if k != "name"]
    mean = {k: sum(v[k] for v in views) / len(views) for k in keys}
    out = {"command": "python benchmarks/baked_diffuse_bound.py " + " ".join(sys.argv[1:]).replace(str(a.run), "RUN"),
           "machine": platform.processor() or platform.machine(), "step": step, "directions": a.directions,
           "views": views, **mean,
           **{f"cost_of_{c}_db": mean["field_vs_gt"] - mean[f"{c}_vs_gt"] for c in a.colour}}
    a.output.write_text(json.dumps(out, indent=1) + "\n")
    print(f"vs photos: field {mean['field_vs_gt']:.2f} dB; at the same points, " + ", ".join(
        f"{c} colour {mean[c + '_vs_gt']:.2f} dB (costs {out[f'cost_of_{c}_db']:.2f})" for c in a.colour))


if __name__ == "__main__":
    main()
