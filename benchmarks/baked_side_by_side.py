"""Side by side on two lego test views: photo, the field (PyTorch), the baked bundle (its PyTorch reference),
and both error maps (|error| x 5), written to docs/figures/baked_vs_field_lego_192.png. Paths as in
docs/benchmarks.md (a 300 s ngp-occ run in /tmp/bq/run, its 192^3 bake in /tmp/baked_quality/baked_192)."""
import torch, imageio.v2 as imageio, numpy as np
from pathlib import Path
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.baked_bundle import load_baked
from ppo_nerf.web.baked_render import render_baked
cfg, model, _, _ = load_run(Path("/tmp/bq/run"), torch.device("cpu"))
data = load_dataset(cfg.data, "test", cfg.downscale)
bg = torch.tensor(cfg.background, dtype=torch.float32)
gts = data.rgb(bg)
m, scene = load_baked(Path("/tmp/baked_quality/baked_192"))
rows = []
for i in (2, 8):
    f = render_view(model, data.cameras, i, model.space, bg)["rgb"]
    b = render_baked(scene, data.cameras, i)["rgb"]
    g = gts[i]
    err = lambda x: (x - g).abs().mean(-1, keepdim=True).mul(5).clamp(0, 1).expand_as(x)
    rows.append(torch.cat([g, f, b, err(f), err(b)], 1))
img = (torch.cat(rows, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
img = np.kron(img, np.ones((2, 2, 1), dtype=np.uint8))
imageio.imwrite("docs/figures/baked_vs_field_lego_192.png", img)
print(img.shape)
