"""Cameras and ray generation: pixel centres, OpenGL axes, focal, distortion, poses."""

import math

import pytest
import torch

from ppo_nerf.data.cameras import (
    Cameras,
    camera_rays,
    distort,
    focal_from_fov,
    generate_rays,
    look_at,
    orbit_cameras,
    undistort,
)


def _one_camera(c2w=None, w=2, h=2, f=1.0, cx=None, cy=None, distortion=None):
    one = torch.ones(1)
    return Cameras(
        c2w=(torch.eye(4) if c2w is None else c2w)[None],
        fx=one * f, fy=one * f,
        cx=one * (w / 2 if cx is None else cx), cy=one * (h / 2 if cy is None else cy),
        width=w, height=h, distortion=distortion,
    )


def test_pixel_centre_ray_identity_camera():
    f = 1.7
    cams = _one_camera(f=f)
    o, d = generate_rays(cams, torch.tensor([0]), torch.tensor([0]), torch.tensor([0]))
    want = torch.tensor([-0.5 / f, 0.5 / f, -1.0])
    torch.testing.assert_close(d[0], want / want.norm())
    torch.testing.assert_close(o[0], torch.zeros(3))
    # bottom-right pixel (1, 1): +x right, -y (down)
    _, d = generate_rays(cams, torch.tensor([0]), torch.tensor([1]), torch.tensor([1]))
    want = torch.tensor([0.5 / f, -0.5 / f, -1.0])
    torch.testing.assert_close(d[0], want / want.norm())


def test_camera_rays_row_major_and_unit():
    cams = _one_camera(w=3, h=2, f=2.0)
    o, d = camera_rays(cams, 0)
    assert o.shape == (6, 3) and d.shape == (6, 3)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(6))
    # index 1 is (x=1, y=0): the centre column of the top row -> x = 0, y > 0
    assert abs(float(d[1, 0])) < 1e-6 and d[1, 1] > 0
    # index 3 is (x=0, y=1): left column, bottom row
    assert d[3, 0] < 0 and d[3, 1] < 0


def test_rays_follow_pose():
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    c2w[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    cams = _one_camera(c2w=c2w, w=1, h=1)
    o, d = generate_rays(cams, torch.tensor([0]), torch.tensor([0]), torch.tensor([0]))
    torch.testing.assert_close(o[0], torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(d[0], torch.tensor([0.0, 0.0, -1.0]))


def test_focal_from_fov():
    assert focal_from_fov(800, 0.6911112070083618) == pytest.approx(1111.1110311937682, rel=1e-9)
    assert focal_from_fov(2, math.pi / 2) == pytest.approx(1.0)


def test_distortion_round_trip():
    g = torch.Generator().manual_seed(0)
    xy = (torch.rand(500, 2, generator=g, dtype=torch.float64) - 0.5) * 1.2
    dist = torch.tensor([[-0.12, 0.03, 0.002, -0.0015]], dtype=torch.float64).expand(500, 4)
    xy_d = distort(xy, dist)
    assert (xy_d - xy).abs().max() > 1e-3  # the model does something
    back = undistort(xy_d, dist)
    assert (back - xy).abs().max() < 1e-5
    # float32 too
    back32 = undistort(xy_d.float(), dist.float())
    assert (back32.double() - xy).abs().max() < 1e-5


def test_generate_rays_undistorts():
    w = h = 8
    f = 6.0
    dist = torch.tensor([[0.1, -0.02, 0.001, 0.002]])
    cams = _one_camera(w=w, h=h, f=f, cx=4.2, cy=3.9, distortion=dist)
    _, d = camera_rays(cams, 0)
    # project the undistorted direction back through the distortion model -> pixel centres
    x = d[:, 0] / -d[:, 2]
    y = -d[:, 1] / -d[:, 2]
    xy_d = distort(torch.stack([x, y], -1), dist.expand(w * h, 4))
    u = xy_d[:, 0] * f + 4.2
    v = xy_d[:, 1] * f + 3.9
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    torch.testing.assert_close(u, xs.reshape(-1).float() + 0.5, atol=1e-4, rtol=0)
    torch.testing.assert_close(v, ys.reshape(-1).float() + 0.5, atol=1e-4, rtol=0)
    # zero distortion equals no distortion
    plain = _one_camera(w=w, h=h, f=f, cx=4.2, cy=3.9)
    zero = _one_camera(w=w, h=h, f=f, cx=4.2, cy=3.9, distortion=torch.zeros(1, 4))
    torch.testing.assert_close(camera_rays(plain, 0)[1], camera_rays(zero, 0)[1])


def test_look_at_opengl_axes():
    c2w = look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0))
    torch.testing.assert_close(c2w[:3, 0], torch.tensor([1.0, 0.0, 0.0]))  # right
    torch.testing.assert_close(c2w[:3, 1], torch.tensor([0.0, 0.0, 1.0]))  # up
    torch.testing.assert_close(c2w[:3, 2], torch.tensor([0.0, -1.0, 0.0]))  # back (looks down -z)
    torch.testing.assert_close(c2w[:3, 3], torch.tensor([0.0, -4.0, 0.0]))
    assert torch.det(c2w[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    # straight down the up axis does not produce NaNs
    top = look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    assert torch.isfinite(top).all()
    torch.testing.assert_close(top[:3, 2], torch.tensor([0.0, 0.0, 1.0]))


def test_orbit_cameras_look_at_centre():
    centre = (0.1, -0.2, 0.3)
    cams = orbit_cameras(8, radius=3.0, elevation_deg=30.0, width=9, height=7, fov_x=0.7, center=centre)
    assert len(cams) == 8 and cams.width == 9 and cams.height == 7
    c = torch.tensor(centre)
    pos = cams.c2w[:, :3, 3]
    torch.testing.assert_close((pos - c).norm(dim=-1), torch.full((8,), 3.0))
    torch.testing.assert_close(pos[:, 2] - c[2], torch.full((8,), 3.0 * math.sin(math.radians(30))))
    fwd = -cams.c2w[:, :3, 2]
    torch.testing.assert_close(fwd, (c - pos) / (c - pos).norm(dim=-1, keepdim=True))
    assert cams.fx[0] == pytest.approx(focal_from_fov(9, 0.7))
    moved = cams.to("cpu")
    assert moved.c2w.shape == (8, 4, 4) and moved.distortion is None


def test_downscaled_and_subset():
    cams = _one_camera(w=10, h=6, f=5.0)
    half = cams.downscaled(2)
    assert (half.width, half.height) == (5, 3)
    assert float(half.fx[0]) == 2.5 and float(half.cx[0]) == 2.5
    assert len(cams[0]) == 1


def test_midpoints_are_the_packed_sample_positions():
    from ppo_nerf.rays import make_ray_bundle, points_along
    from ppo_nerf.samplers.bins import pack_dense, uniform_bins

    g = torch.Generator().manual_seed(0)
    o = torch.randn(8, 3, generator=g) * 3
    d = torch.nn.functional.normalize(-o + 0.1 * torch.randn(8, 3, generator=g), dim=-1)
    rays = make_ray_bundle(o, d, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    starts, ends = uniform_bins(rays, 16, False)
    dense = rays.midpoints(starts, ends)  # (R, K, 3)
    packed = pack_dense(starts, ends, torch.ones_like(starts, dtype=torch.bool))
    assert torch.equal(packed.positions(rays), dense[packed.ray_indices, packed.extras["bin_index"]])
    assert torch.equal(points_along(o, d, torch.full((8,), 2.0)), o + 2.0 * d)
