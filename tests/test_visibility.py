"""Cells no training camera sees (samplers/visibility.py) and the grid that keeps them empty."""

import math
from dataclasses import replace

import pytest
import torch

from ppo_nerf.data.cameras import Cameras, camera_rays, look_at, orbit_cameras
from ppo_nerf.samplers.bins import uniform_bins
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridConfig, cell_ijk
from ppo_nerf.samplers.visibility import cells_seen, image_extent
from ppo_nerf.space import SceneSpace

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
R = 24


def _cameras(n=3, distortion=None) -> Cameras:
    """``n`` cameras on an arc on one side of the box (radius 3, 30 degrees up), 24x16 pixels."""
    cams = orbit_cameras(8, radius=3.0, elevation_deg=30.0, width=24, height=16, fov_x=math.radians(50))[:n]
    return cams if distortion is None else replace(cams, distortion=torch.tensor([distortion] * n))


def _points_on_training_rays(space: SceneSpace, cams: Cameras) -> torch.Tensor:
    """Jittered points in all 192 intervals of every pixel's ray of every camera (N, 3)."""
    pts = []
    for i in range(len(cams)):
        o, d = camera_rays(cams, i)
        rays = space.ray_bundle(o, d)
        starts, ends = uniform_bins(rays, 192, True)
        t = starts + torch.rand_like(starts) * (ends - starts)
        keep = ends > starts
        pts.append((o[:, None] + t[..., None] * d[:, None])[keep])
    return torch.cat(pts)


@pytest.mark.parametrize("unbounded", [False, True])
@pytest.mark.parametrize("distortion", [None, (-0.25, 0.05, 0.002, -0.001)])
def test_every_cell_a_training_ray_crosses_is_seen(unbounded, distortion):
    """The test is conservative: every point of every training ray (pixel centres, all intervals, a
    barrel-distorted lens among them) lies in a seen cell, and a fair share of cells is unseen (a
    bounded box that holds the cameras, so that there is space behind them)."""
    torch.manual_seed(0)
    space = SceneSpace(BOX, True) if unbounded else SceneSpace(3.5 * BOX)
    cams = _cameras(distortion=distortion)
    seen = cells_seen(space, R, cams)
    grid = OccupancyGrid(OccupancyGridConfig(resolution=R), space)
    crossed = grid.cell_index(_points_on_training_rays(space, cams))
    assert bool((seen[crossed] > 0).all())
    # in the contracted shell a cell's sphere is large and the test loose: 2.5% unseen there, 39% in the box
    assert (0.01 if unbounded else 0.2) < float((seen == 0).float().mean()) < 0.95


def test_the_cameras_see_what_is_before_them_and_not_what_is_behind():
    """Hand-placed cells: one camera at +3 z looking at the origin sees the centre cell, not a cell
    behind it, and two cameras looking at each other both see the middle (counts add)."""
    space = SceneSpace(torch.tensor([[-4.0, -4.0, -4.0], [4.0, 4.0, 4.0]]))
    one = Cameras(c2w=look_at((0, 0, 3), (0, 0, 0), up=(0, 1, 0))[None], fx=torch.tensor([20.0]),
                  fy=torch.tensor([20.0]), cx=torch.tensor([12.0]), cy=torch.tensor([8.0]), width=24, height=16)
    seen = cells_seen(space, 16, one)
    r = 16

    def flat(i, j, k):
        return (i * r + j) * r + k

    assert int(seen[flat(8, 8, 8)]) == 1  # the origin's cell
    assert int(seen[flat(8, 8, 15)]) == 0  # behind the camera, on its axis
    assert int(seen[flat(15, 8, 8)]) == 0  # far out to the side, level with the origin
    both = Cameras(c2w=torch.stack([one.c2w[0], look_at((0, 0, -3), (0, 0, 0), up=(0, 1, 0))]),
                   fx=one.fx.repeat(2), fy=one.fy.repeat(2), cx=one.cx.repeat(2), cy=one.cy.repeat(2),
                   width=24, height=16)
    assert int(cells_seen(space, 16, both)[flat(8, 8, 8)]) == 2


def test_a_barrel_lens_widens_the_image_beyond_the_pinhole():
    plain, barrel = _cameras(1), _cameras(1, distortion=(-0.25, 0.05, 0.0, 0.0))
    x0, x1, y0, y1 = image_extent(plain, 0)
    b0, b1, c0, c1 = image_extent(barrel, 0)
    assert x0 == pytest.approx(-12 / float(plain.fx[0])) and y1 == pytest.approx(8 / float(plain.fy[0]))
    assert b0 < x0 and b1 > x1 and c0 < y0 and c1 > y1


def test_cell_ijk_round_trips_the_cell_index():
    space = SceneSpace(BOX, unbounded=True)
    grid = OccupancyGrid(OccupancyGridConfig(resolution=8), space)
    idx = torch.arange(8 ** 3)
    centres = space.from_unit((cell_ijk(idx, 8) + 0.5) / 8)
    assert torch.equal(grid.cell_index(centres), idx)


def test_the_grid_keeps_unseen_cells_empty_through_its_refreshes():
    """After ``mark_unseen``, a refresh from a density that is high everywhere marks every seen cell
    occupied and no unseen one; without ``cull_unseen`` the refresh is the grid's own."""
    space = SceneSpace(BOX, unbounded=True)
    seen = cells_seen(space, R, _cameras()) > 0
    grid = OccupancyGrid(OccupancyGridConfig(resolution=R, cull_unseen=True), space)
    grid.mark_unseen(seen)
    assert torch.equal(grid.binary, seen)

    def dense(x):
        return torch.full((len(x),), 50.0)

    for _ in range(3):
        grid.refresh(dense, all_cells=True)
    assert torch.equal(grid.binary, seen)
    assert "seen" not in grid.state_dict()  # the trainer marks it again on resume, from the cameras
    plain = OccupancyGrid(OccupancyGridConfig(resolution=R), space)
    plain.refresh(dense, all_cells=True)
    assert bool(plain.binary.all())


def test_training_with_cull_unseen_keeps_those_cells_empty_and_logs_how_many(tmp_path, small_config):
    """ngp-capture with ``--cull-unseen`` on a small room: the log says which share of cells no
    training camera sees, and the saved grid has none of them occupied."""
    import json

    from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint
    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.engine.trainer import train

    scene = make_environment_scene(tmp_path / "room", n_views=8, resolution=32, seed=0)
    cfg = small_config("ngp-capture", scene, 6, **{"model.sampler.occupancy.cull_unseen": True,
                                                   "model.sampler.occupancy.resolution": 64})
    train(cfg, tmp_path / "run", quiet=True)
    log = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert [0.0 < e["sampler/unseen_fraction"] < 1.0 for e in log if "sampler/unseen_fraction" in e] == [True]
    data = load_dataset(scene, "train")
    seen = cells_seen(SceneSpace(data.inner_aabb, True), 64, data.cameras) > 0
    binary = read_checkpoint(list_checkpoints(tmp_path / "run")[-1])["model"]["grid.binary"]
    assert not bool(binary[~seen].any()) and bool(binary[seen].any())
