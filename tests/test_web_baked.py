"""The baked bundle (``export --format baked``): round trip, the distance grid, the reference march, errors."""

import json
import shutil

import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view, single_camera
from ppo_nerf.pipeline import load_run
from ppo_nerf.data.cameras import camera_rays
from ppo_nerf.web.bake import BakeConfig, chebyshev_distance, fit_colour, lattice_lengths, sheen_codes, sheen_values, \
    view_directions, voxel_size
from ppo_nerf.web.baked_bundle import BakedScene, export_baked_run, load_baked, unbounded_max_steps
from ppo_nerf.web import baked_render
from ppo_nerf.web.baked_render import SKIP_TRIES, march, march_unbounded, render_baked
from ppo_nerf.web.bundle import BundleError, check_bundle, load_bundle, read_manifest, read_tensors

RES = 32
"""Voxels per side of the tests' baked grid (the tiny scene at 32x32 pixels)."""


@pytest.fixture(scope="module")
def baked(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked") / "bundle"
    export_baked_run(tiny_ppo_run, out, BakeConfig(resolution=RES))
    return out


@pytest.fixture(scope="module")
def baked_diffuse(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked_diffuse") / "bundle"
    export_baked_run(tiny_ppo_run, out, BakeConfig(resolution=RES, colour="diffuse"))
    return out


def test_manifest_and_sizes(baked):
    m = check_bundle(baked)
    assert m["kind"] == "baked" and m["sampler"]["modes"] == ["baked"] and m["field"]["resolution"] == RES
    t, dims = m["tensors"], m["field"]["dims"]
    assert all(1 <= n <= RES for n in dims) and all(a + n <= RES for a, n in zip(m["field"]["first"], dims))
    assert t["baked.voxels"]["shape"] == [*dims, 4] and t["baked.voxels"]["dtype"] == "uint8"
    assert t["baked.voxels"]["nbytes"] == dims[0] * dims[1] * dims[2] * 4 and t["baked.alpha"]["shape"] == [256]
    assert m["field"]["sheen"] == "baked.sheen" and t["baked.sheen"]["shape"] == [*dims, 4]
    assert t["baked.sheen"]["dtype"] == "uint8" and m["field"]["sheen_scale"] > 0
    assert (baked / "baked.js").is_file()
    assert "run" not in m["source"] and m["source"]["step"] > 0


def test_the_grid_is_the_occupied_box(baked, tiny_ppo_run):
    """Each of the box's six faces has an occupied voxel, and the box sits on the scene box's lattice."""
    m, scene = load_baked(baked)
    occ = torch.nonzero(scene.voxels.view(*m["field"]["dims"], 4)[..., 3] > 0)
    assert torch.equal(occ.amin(0), torch.zeros(3, dtype=torch.int64))
    assert torch.equal(occ.amax(0) + 1, torch.tensor(m["field"]["dims"]))
    lo, hi = torch.tensor(m["scene"]["aabb"], dtype=torch.float64)
    first = torch.tensor(m["field"]["first"], dtype=torch.float64)
    want = lo + first * (hi - lo) / RES
    assert torch.allclose(torch.tensor(m["field"]["box"][0], dtype=torch.float64), want, atol=1e-9)


def test_the_occupied_box_renders_what_the_whole_lattice_renders(baked):
    """The same voxels placed back on the scene box's whole RES^3 lattice render the same image (only the
    march's first sample moves with the box it starts in)."""
    m, scene = load_baked(baked)
    (a, b, c), (nx, ny, nz) = m["field"]["first"], m["field"]["dims"]
    whole = torch.zeros(RES, RES, RES, 4, dtype=torch.uint8)
    whole[a:a + nx, b:b + ny, c:c + nz] = scene.voxels.view(nx, ny, nz, 4).to(torch.uint8)
    occupied = whole[..., 3] > 0
    whole[..., 0] = torch.where(occupied, whole[..., 0], chebyshev_distance(occupied))
    sheen = torch.zeros(RES, RES, RES, 4, dtype=torch.uint8)
    sheen[a:a + nx, b:b + ny, c:c + nz] = torch.from_numpy(read_tensors(baked, m)["baked.sheen"].copy())
    field = {**m["field"], "dims": [RES] * 3, "box": m["scene"]["aabb"], "voxels": "v", "alpha": "a", "sheen": "s"}
    sampler = {**m["sampler"], "max_steps": 4 * RES}
    full = BakedScene({**m, "field": field, "sampler": sampler},
                      {"v": whole.numpy(), "a": scene.alpha.numpy(), "s": sheen.numpy()})
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 32, 32, m["camera"]["fov_x"])
    value = float(psnr(render_baked(scene, cam, 0)["rgb"], render_baked(full, cam, 0)["rgb"]))
    print(f"occupied box vs whole lattice {value:.2f} dB")
    assert value >= 35.0


@pytest.mark.parametrize("colour", ["sh1-grey", "diffuse"])
def test_quantization_error_is_bounded(baked, baked_diffuse, tiny_ppo_run, colour):
    """Every occupied voxel's colour, sheen and opacity are the field's, to half a step of 8 bits: the colour
    (and k) fitted to the field's colours from the training cameras' directions, weighted by their cosine
    with the density gradient (diffuse: their weighted mean)."""
    bundle = baked if colour == "sh1-grey" else baked_diffuse
    m, scene = load_baked(bundle)
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    v = scene.voxels.view(*m["field"]["dims"], 4)
    local = torch.nonzero(v[..., 3] > 0)[:200]
    assert len(local) > 0
    occ = local + torch.tensor(m["field"]["first"])
    centre = model.space.from_unit((occ.float() + 0.5) / RES).requires_grad_(True)
    (grad,) = torch.autograd.grad(model.field.density(centre).sum(), centre)
    centre = centre.detach()
    cameras = torch.tensor(json.loads((tiny_ppo_run / "scene.json").read_text())["camera_centres"])
    dirs = view_directions(centre, cameras, m["field"]["directions"])
    assert dirs.shape[1] == min(m["field"]["directions"], len(cameras))
    w = (dirs * torch.nn.functional.normalize(grad, dim=-1)[:, None]).sum(-1).clamp_min(0) + 1e-4
    with torch.no_grad():
        rgb = torch.stack([model.field(centre, dirs[:, j])[1] for j in range(dirs.shape[1])], 1)
    base, k = fit_colour(dirs, w, rgb, colour)
    got = v[local[:, 0], local[:, 1], local[:, 2], :3].float() / 255
    assert (got - base.clamp(0, 1)).abs().max() <= 0.5 / 255 + 1e-4
    if colour == "diffuse":
        assert scene.sheen is None and "sheen" not in m["field"]
        assert torch.allclose(base, (w[..., None] * rgb).sum(1) / w.sum(1, keepdim=True))
    else:
        scale = m["field"]["sheen_scale"]
        flat = (local[:, 0] * v.shape[1] + local[:, 1]) * v.shape[2] + local[:, 2]
        inside = (k.abs() <= scale).all(-1)  # the rest are clipped to the scale
        assert inside.float().mean() > 0.9
        assert (scene.sheen[flat][inside] - k[inside]).abs().max() <= 0.5 * scale / 127 + 1e-5
    h = voxel_size(model, RES)
    n = m["field"]["supersample"]
    sub = torch.stack(torch.meshgrid(*[(torch.arange(n) + 0.5) / n / RES] * 3, indexing="ij"), -1).view(-1, 3)
    u = (occ.float()[:, None, :] / RES + sub).reshape(-1, 3)
    with torch.no_grad():
        sigma = model.field.density(model.space.from_unit(u)).view(len(occ), -1).mean(1)
    a = v[local[:, 0], local[:, 1], local[:, 2], 3].float() / 255
    assert (a - (1 - torch.exp(-sigma * h))).abs().max() <= 0.5 / 255 + 1e-4


def test_fit_colour_recovers_a_sheen():
    """Colours that are exactly base + k . d over 12 directions give back base and k; the diffuse fit is
    their weighted mean; the sheen's 8-bit codes decode to k within half a step."""
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(50, 12, 3, generator=g), dim=-1)
    base, k = torch.rand(50, 3, generator=g), 0.3 * torch.randn(50, 3, generator=g)
    rgb = base[:, None, :] + (dirs * k[:, None, :]).sum(-1, keepdim=True)
    w = torch.rand(50, 12, generator=g) + 0.1
    b, kk = fit_colour(dirs.double(), w.double(), rgb.double(), "sh1-grey")
    assert torch.allclose(b.float(), base, atol=1e-3) and torch.allclose(kk.float(), k, atol=1e-3)
    mean, none = fit_colour(dirs, w, rgb, "diffuse")
    assert none is None and torch.allclose(mean, (w[..., None] * rgb).sum(1) / w.sum(1, keepdim=True))
    codes, scale = sheen_codes(k)
    assert codes.dtype == torch.uint8 and int(codes.min()) >= 1
    inside = k.abs() <= scale
    assert inside.float().mean() > 0.99
    assert (sheen_values(codes, scale) - k)[inside].abs().max() <= 0.5 * scale / 127 + 1e-6


def test_a_zero_sheen_renders_the_diffuse_march(baked):
    """k = 0 everywhere renders what the same voxels render without the sheen; the occupied samples (those that
    read the sheen) are a part of the samples."""
    m, scene = load_baked(baked)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 24, 20, m["camera"]["fov_x"])
    with_sheen = render_baked(scene, cam, 0)
    hits = with_sheen["hits_per_ray"]
    assert float(hits.sum()) > 0 and bool((hits <= with_sheen["samples_per_ray"]).all())
    scene.sheen = torch.zeros_like(scene.sheen)
    zero = render_baked(scene, cam, 0)
    scene.sheen = None
    plain = render_baked(scene, cam, 0)
    assert torch.allclose(zero["rgb"], plain["rgb"], atol=1e-6)
    assert torch.equal(plain["hits_per_ray"], with_sheen["hits_per_ray"])
    assert not torch.allclose(with_sheen["rgb"], plain["rgb"], atol=1e-3)


def test_chebyshev_distance_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    occ = torch.rand(9, 9, 9, generator=g) < 0.02
    occ[1, 2, 3] = True
    d = chebyshev_distance(occ).long()
    pts = torch.nonzero(occ)
    ijk = torch.stack(torch.meshgrid(*[torch.arange(9)] * 3, indexing="ij"), -1).view(-1, 1, 3)
    brute = (ijk - pts[None]).abs().amax(-1).amin(-1).view(9, 9, 9)
    assert torch.equal(d, brute)


def test_skipping_changes_nothing_but_the_fetches(baked):
    """The distance jumps (fast path) render what stepping through every voxel (D = 1 everywhere) renders."""
    m, scene = load_baked(baked)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 24, 20, m["camera"]["fov_x"])
    fast = render_baked(scene, cam, 0)
    empty = scene.voxels[:, 3] == 0
    scene.voxels[empty, 0] = 1
    plain = render_baked(scene, cam, 0)
    assert torch.allclose(fast["rgb"], plain["rgb"], atol=1e-6)
    assert fast["samples_per_ray"].sum() < plain["samples_per_ray"].sum()


def test_baked_render_is_close_to_the_field(baked, baked_diffuse, tiny_ppo_run):
    """The reference render of the baked grid against the neural bundle's render of the same camera; the
    sheen's colour at least as close as the diffuse one."""
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    values = []
    for bundle in (baked, baked_diffuse):
        m, scene = load_baked(bundle)
        cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 32, 32, m["camera"]["fov_x"])
        ref = render_view(model, cam, 0, model.space, scene.background)["rgb"]
        values.append(float(psnr(render_baked(scene, cam, 0)["rgb"], ref)))
    print(f"baked vs field: sh1-grey {values[0]:.2f} dB, diffuse {values[1]:.2f} dB")
    assert values[1] >= 20.0 and values[0] >= values[1] - 0.1


def test_march_of_a_ray_that_misses(baked):
    _, scene = load_baked(baked)
    out = march(scene, torch.tensor([[0.0, 0.0, 50.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert int(out["samples"][0]) == 0 and torch.allclose(out["rgb"][0], scene.background)


def test_truncated_and_corrupt_baked_bundles_are_one_line_errors(baked, tmp_path, capsys):
    b = tmp_path / "b"
    shutil.copytree(baked, b)
    data = (b / "weights.bin").read_bytes()
    (b / "weights.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError, match="truncated"):
        load_baked(b)
    assert main(["view", "--bundle", str(b), "--no-browser", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "weights.bin" in err and "Traceback" not in err
    flipped = bytearray(data)
    flipped[100] ^= 0xFF
    (b / "weights.bin").write_bytes(bytes(flipped))
    with pytest.raises(BundleError, match="SHA-256"):
        load_baked(b)
    m = json.loads((b / "manifest.json").read_text())
    m["field"]["dims"] = [2 * n for n in m["field"]["dims"]]
    (b / "weights.bin").write_bytes(data)
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: inconsistent"):
        load_baked(b)
    m = json.loads((baked / "manifest.json").read_text())
    m["tensors"]["baked.sheen"]["shape"] = [m["tensors"]["baked.sheen"]["nbytes"]]  # the same bytes, flat
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: inconsistent .*sheen"):
        load_baked(b)
    del m["field"]["dims"]  # a bundle of the first layout (the whole scene box): one line, what to do
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="first layout .* export it again"):
        load_baked(b)


def test_neural_loader_refuses_a_baked_bundle(baked):
    with pytest.raises(BundleError, match="baked bundle"):
        load_bundle(baked)
    assert read_manifest(baked)["kind"] == "baked"


def test_cli_export_baked(tiny_ppo_run, tmp_path, capsys):
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "b"), "--format", "baked",
                 "--bake-resolution", "16"]) == 0
    assert "(u8)" in capsys.readouterr().out
    assert read_manifest(tmp_path / "b")["field"]["resolution"] == 16
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "c"), "--format", "baked",
                 "--bake-resolution", "16", "--bake-colour", "diffuse", "--bake-min-code", "4",
                 "--early-termination", "0.001"]) == 0
    m = read_manifest(tmp_path / "c")
    assert "sheen" not in m["field"] and m["field"]["min_code"] == 4 and m["sampler"]["early_termination"] == 0.001
    assert read_manifest(tmp_path / "b")["sampler"]["early_termination"] == BakeConfig().early_termination
    capsys.readouterr()
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "d"), "--format", "baked",
                 "--bake-min-code", "300"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--bake-min-code 300" in err and "Traceback" not in err


def test_view_run_format_baked_exports_once(tiny_ppo_run, tmp_path):
    """``view --run RUN --format baked`` serves RUN/baked-bundle, exported once and again when stale; the
    neural RUN/bundle is a folder of its own."""
    from ppo_nerf.web.live import bundle_for_run

    run = tmp_path / "run"
    shutil.copytree(tiny_ppo_run, run)
    b = bundle_for_run(run, quiet=True, kind="baked", bake=BakeConfig(resolution=16))
    assert b == run / "baked-bundle" and read_manifest(b)["kind"] == "baked"
    first = (b / "manifest.json").stat().st_mtime_ns
    assert bundle_for_run(run, quiet=True, kind="baked") == b and (b / "manifest.json").stat().st_mtime_ns == first
    m = json.loads((b / "manifest.json").read_text())
    del m["field"]["dims"]  # a baked bundle of the first layout (the whole scene box)
    (b / "manifest.json").write_text(json.dumps(m))
    bundle_for_run(run, quiet=True, kind="baked", bake=BakeConfig(resolution=16))
    assert "dims" in read_manifest(b)["field"]
    assert read_manifest(bundle_for_run(run, quiet=True)).get("kind", "neural") == "neural"


# ---------------------------------------------------------------- unbounded scenes: the contracted lattice
@pytest.fixture(scope="module")
def baked_room(tiny_environment_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked_room") / "bundle"
    export_baked_run(tiny_environment_run, out, BakeConfig(resolution=RES))
    return out


def test_an_unbounded_bake_is_the_contracted_lattice(baked_room, tiny_environment_run):
    """The room's grid covers part of the grids' [0, 1]^3 (contracted space), with the thickness table in
    place of the alpha table, and each occupied voxel's opacity is the field's over that voxel's own world
    length, to half a step of 8 bits."""
    m, scene = load_baked(baked_room)
    f = m["field"]
    assert m["scene"]["unbounded"] and scene.unbounded and "thickness" in f and "alpha" not in f
    lo, hi = f["box"]
    assert all(0.0 <= a < b <= 1.0 for a, b in zip(lo, hi))
    assert torch.allclose(torch.tensor(lo, dtype=torch.float64), torch.tensor(f["first"], dtype=torch.float64) / RES)
    _, model, _, _ = load_run(tiny_environment_run, torch.device("cpu"))
    v = scene.voxels.view(*f["dims"], 4)
    local = torch.nonzero(v[..., 3] > 0)
    assert len(local) > 0
    local = local[torch.randperm(len(local), generator=torch.Generator().manual_seed(0))[:300]]
    unit = ((local + torch.tensor(f["first"])).float() + 0.5) / RES
    with torch.no_grad():
        sigma = model.field.density(model.space.from_unit(unit))
    h = lattice_lengths(float(model.space.half), unit, RES)
    assert float(h.min()) == pytest.approx(f["voxel_size"], rel=1e-5) or float(h.min()) > f["voxel_size"]
    a = v[local[:, 0], local[:, 1], local[:, 2], 3].float() / 255
    assert (a - (1 - torch.exp(-sigma * h))).abs().max() <= 0.5 / 255 + 1e-4
    assert torch.allclose(scene.alpha[1:255], -torch.log1p(-torch.arange(1, 255) / 255.0), rtol=1e-5)


def test_lattice_lengths_follow_the_contraction():
    """Inside the box a voxel is 4 half-sizes / R long; beyond it, as long as the world span of one voxel along
    a radial line (the contraction's stretch, |x_n|^2 at the centre)."""
    from ppo_nerf.space import uncontract

    r, half = 64, 1.5
    inner = lattice_lengths(half, torch.tensor([[0.5, 0.5, 0.5], [0.3, 0.7, 0.6]]), r)
    assert torch.allclose(inner, torch.full((2,), half * 4 / r))
    u = torch.tensor([[0.9, 0.5, 0.5]], dtype=torch.float64)
    du = torch.tensor([[0.5 / r, 0.0, 0.0]], dtype=torch.float64)
    span = half * (uncontract(4 * (u + du) - 2) - uncontract(4 * (u - du) - 2)).norm(dim=-1)
    assert float(lattice_lengths(half, u, r)) == pytest.approx(float(span), rel=1e-2)


def _shell_scene(baked_room, r: int = 64) -> BakedScene:
    """A synthetic unbounded grid on the room bundle's camera: a wall where the contracted max norm is 1.75
    to 1.95 (in the shell, beyond the camera, as a room's walls are) and a block in the middle, empty space
    between (the tiny run's own field is fog everywhere after 40 steps, so there is nothing to skip)."""
    m, scene = load_baked(baked_room)
    u = (torch.stack(torch.meshgrid(*[torch.arange(r)] * 3, indexing="ij"), -1).float() + 0.5) / r
    radius = (4 * u - 2).abs().amax(-1)
    occupied = ((radius >= 1.75) & (radius <= 1.95)) | ((u - 0.5).abs().amax(-1) < 0.06)
    g = torch.Generator().manual_seed(0)
    voxels = torch.randint(0, 256, (r, r, r, 4), generator=g, dtype=torch.uint8)
    voxels[..., 3] = torch.where(occupied, torch.tensor(250, dtype=torch.uint8), torch.tensor(0, dtype=torch.uint8))
    voxels[..., 0] = torch.where(occupied, voxels[..., 0], chebyshev_distance(occupied))
    sheen = torch.randint(96, 160, (r, r, r, 4), generator=g, dtype=torch.uint8)
    step = 4.0 / r / 2
    field = {**m["field"], "resolution": r, "dims": [r] * 3, "first": [0, 0, 0], "box": [[0.0] * 3, [1.0] * 3],
             "voxels": "v", "sheen": "s", "thickness": "a"}
    sampler = {**m["sampler"], "step": step, "max_steps": unbounded_max_steps(step)}
    return BakedScene({**m, "field": field, "sampler": sampler},
                      {"v": voxels.numpy(), "s": sheen.numpy(), "a": scene.alpha.numpy()})


def test_unbounded_skipping_renders_what_stepping_renders(baked_room, monkeypatch):
    """The skips of the unbounded march (a local estimate, checked where it lands) against a march through
    every sample, on a grid with walls in the contracted shell and empty space to skip; and the whole free
    distance, tried first, pays against half of it alone."""
    m, _ = load_baked(baked_room)
    scene = _shell_scene(baked_room)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 32, 24, m["camera"]["fov_x"])
    o, d = camera_rays(cam, 0)
    fast = march_unbounded(scene, o, d)
    plain = march_unbounded(scene, o, d, skip=False)
    value = float(psnr(fast["rgb"], plain["rgb"]))
    print(f"unbounded: skipping vs stepping {value:.2f} dB, {fast['samples'].float().mean():.1f} vs "
          f"{plain['samples'].float().mean():.1f} fetches per ray")
    assert float(plain["opacity"].min()) > 0.99  # every ray meets the wall
    assert value >= 40.0
    assert fast["samples"].float().mean() < 0.5 * plain["samples"].float().mean()
    empty = (fast["iterations"] - fast["hits"]).sum()  # each empty sample checks one or both tries
    assert empty <= fast["checks"].sum() <= len(SKIP_TRIES) * empty and int(plain["checks"].sum()) == 0
    monkeypatch.setattr(baked_render, "SKIP_TRIES", (0.5,))
    halves = march_unbounded(scene, o, d)
    assert float(psnr(halves["rgb"], plain["rgb"])) >= 40.0
    assert fast["samples"].float().mean() < 0.8 * halves["samples"].float().mean()


def test_unbounded_baked_render_is_close_to_the_field(baked_room, tiny_environment_run):
    m, scene = load_baked(baked_room)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 32, 32, m["camera"]["fov_x"])
    ours = render_baked(scene, cam, 0)
    _, model, _, _ = load_run(tiny_environment_run, torch.device("cpu"))
    ref = render_view(model, cam, 0, model.space, scene.background)["rgb"]
    value = float(psnr(ours["rgb"], ref))
    print(f"unbounded baked vs field {value:.2f} dB, {ours['samples_per_ray'].mean():.1f} fetches per pixel")
    assert value >= 20.0
    assert float(ours["opacity"].min()) > 0.9  # the room is opaque at every pixel
