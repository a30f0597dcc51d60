"""The web bundle: manifest contract, weights round trip, the PyTorch reference renderer, errors."""

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import single_camera
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bundle import BundleError, check_bundle, load_bundle, read_manifest
from ppo_nerf.web.export import ALIGN, FORMAT_VERSION, HASH_BLOCK_ROWS, export_run, pack_bits
from ppo_nerf.web.quantize import block_scales, dequantize, level_scales, quantize

Q8_MIN_PSNR = 80.0
"""q8 bundle vs the run's float32 model, ppo mode, on the tiny run: measured 104.7-105.0 dB (f16: 104.9-105.2).
This 60-step field leans on its MLP biases, so a wrong decode costs less than on lego: a table 10 % off in
scale renders at 66 dB, one shifted by a row at 57 dB, a zero table at 46 dB; 80 dB fails all three."""


@pytest.fixture(scope="module")
def bundle(tiny_bundles):
    """The default export: q8."""
    return tiny_bundles["q8"]


@pytest.fixture(scope="module")
def bundle_f16(tiny_bundles):
    return tiny_bundles["f16"]


def strings(obj):
    """Every string value in a JSON document."""
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from strings(v)


def test_manifest_contract(bundle, tiny_ppo_run):
    m = read_manifest(bundle)
    assert m["format"] == "ppo-nerf-web" and m["format_version"] == FORMAT_VERSION == 3 and m["precision"] == "q8"
    for key in ("scene", "camera", "field", "sampler", "tensors", "weights"):
        assert key in m
    assert len(m["camera"]["c2w"]) == 16 and m["camera"]["fov_x"] > 0
    assert m["sampler"]["kind"] == "ppo" and m["sampler"]["modes"] == ["ppo", "occupancy", "uniform"]
    assert m["field"]["grid"]["log2_hashmap_size"] == 14
    blob = (bundle / "weights.bin").read_bytes()
    assert len(blob) == m["weights"]["bytes"] and hashlib.sha256(blob).hexdigest() == m["weights"]["sha256"]
    spans = sorted((t["offset"], t["offset"] + t["nbytes"]) for t in m["tensors"].values())
    for (a0, a1), (b0, _) in zip(spans, spans[1:]):
        assert a1 <= b0, "tensors overlap"
    table = "field.encoding.params"
    for name, t in m["tensors"].items():
        assert t["offset"] % ALIGN == 0
        assert t["nbytes"] == int(np.prod(t["shape"])) * np.dtype(t["dtype"]).itemsize
        want = {table: "int8", f"{table}.scale": "float32"}.get(name, "uint8" if name.startswith("grid.") else "float16")
        assert t["dtype"] == want, name
        assert ("quantization" in t) == (name == table)
    n_rows = m["field"]["grid"]["n_rows"]
    assert m["tensors"][table]["shape"] == [n_rows, 2]
    assert m["tensors"][table]["quantization"] == {
        "scheme": "int8-block", "scale": f"{table}.scale", "block_rows": HASH_BLOCK_ROWS, "bits": 8,
        "decode": "float16(float32(q) * scale[row // block_rows]), round to nearest even"}
    assert m["tensors"][f"{table}.scale"]["shape"] == [-(-n_rows // HASH_BLOCK_ROWS)]
    r = m["sampler"]["occupancy"]["resolution"]
    assert m["tensors"]["grid.binary"]["shape"] == [r ** 3 // 8]
    assert m["tensors"]["grid.binary"]["storage"]["count"] == r ** 3
    assert m["tensors"]["grid.occs"]["storage"]["scheme"] == "unit8"
    for f in ("index.html", "main.js", "renderer.js", "shaders.js", "camera.js", "gl.js", "loader.js", "style.css"):
        assert (bundle / f).is_file(), f
    # no local path: method, checkpoint file name and step only
    assert m["source"] == {"method": "ppo-nerf", "checkpoint": m["source"]["checkpoint"], "step": 60}
    assert "/" not in m["source"]["checkpoint"]
    for v in strings(m):
        assert not os.path.isabs(v) and str(tiny_ppo_run.parent) not in v and os.path.expanduser("~") not in v, v


def test_quantizer_and_its_reference_decode():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1e-4, 1e-4, (300, 2)), rng.laplace(0, 0.05, (700, 2))]).astype(np.float32)
    x[500, 1] = -0.9  # one large value sets the second level's step
    offsets, sizes = (0, 300), (300, 700)
    s = level_scales(x, offsets, sizes, 128)
    assert s.dtype == np.float32 and s.shape == (8,)
    assert s[0] == np.float32(np.abs(x[:300]).max() / 127) and s[3] == np.float32(0.9 / 127)  # block 2 straddles
    assert np.all(s[3:] == s[3])
    q = quantize(x, s, 128)
    assert q.dtype == np.int8 and np.abs(q).max() == 127 and q[500, 1] == -127
    deq = dequantize(q, s, 128)
    assert deq.dtype == np.float16
    step = np.repeat(s, 128)[:1000, None]
    assert np.all(np.abs(deq.astype(np.float64) - x) <= 0.5 * step + 2.0 ** -11 * np.abs(x) + 1e-7)
    # a level of untrained +-1e-4 rows, quantized with the step of the level beside it, is all zeros
    s_big = np.full(8, 0.9 / 127, np.float32)
    assert not quantize(x[:300], s_big, 128).any()
    # the reference rule, element by element
    i, j = 777, 1
    assert deq[i, j] == np.float16(np.float32(q[i, j]) * s[i // 128])
    assert quantize(np.zeros((4, 3)), np.zeros(1, np.float32), 4).tolist() == [[0] * 3] * 4  # zero scale
    assert np.array_equal(block_scales(x, 1000), [np.float32(0.9 / 127)])
    with pytest.raises(ValueError, match="do not cover"):
        dequantize(q, s[:2], 128)


def test_q8_decode_equals_the_reference(bundle, tiny_ppo_run):
    """load_bundle's table is float16(float32(q) * scale) of weights.bin's bytes, computed here on its own."""
    m = read_manifest(bundle)
    blob = (bundle / "weights.bin").read_bytes()
    t, ts = m["tensors"]["field.encoding.params"], m["tensors"]["field.encoding.params.scale"]
    q = np.frombuffer(blob, np.int8, t["nbytes"], t["offset"]).reshape(t["shape"])
    scales = np.frombuffer(blob, "<f4", ts["nbytes"] // 4, ts["offset"])
    B = t["quantization"]["block_rows"]
    ref = np.empty(q.shape, np.float16)
    for b, sc in enumerate(scales):
        ref[b * B:(b + 1) * B] = (q[b * B:(b + 1) * B].astype(np.float32) * np.float32(sc)).astype(np.float16)
    _, bm = load_bundle(bundle)
    assert torch.equal(bm.field.encoding.params, torch.from_numpy(ref.astype(np.float32)))
    # and it is the run's table to within half a step, plus float16's rounding
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    x = model.field.encoding.params.detach()
    err = (x - bm.field.encoding.params).abs()
    step = torch.from_numpy(np.repeat(scales, B)[: q.shape[0]].copy())[:, None]
    assert bool((err <= 0.5 * step + 2.0 ** -11 * x.abs() + 1e-7).all())
    # every other weight is float16, as in the f16 bundle
    assert torch.equal(bm.field.color_mlp[0].weight, model.field.color_mlp[0].weight.half().float())
    assert torch.equal(bm.agent.actor[0].weight, model.agent.actor[0].weight.half().float())


def test_bitfield_order():
    bits = torch.zeros(16, dtype=torch.bool)
    bits[0] = bits[9] = True
    assert pack_bits(bits).tolist() == [1, 2]  # cell c is bit c & 7 of byte c >> 3


@pytest.mark.parametrize("precision, min_psnr", [("f16", 40.0), ("q8", Q8_MIN_PSNR)])
def test_bundle_renders_like_the_run(tiny_ppo_run, bundle, bundle_f16, precision, min_psnr):
    """float16 weights and uint8 grid opacities barely change the image, nor does the 8-bit table; early
    termination only drops samples."""
    b = bundle if precision == "q8" else bundle_f16
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    m = read_manifest(b)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 24, 20, m["camera"]["fov_x"])
    bg = torch.ones(3)
    ref = render_view(model, cam, 0, model.space, bg)
    for mode in ("ppo", "occupancy", "uniform"):
        _, bm = load_bundle(b, mode)
        out = render_view(bm, cam, 0, bm.space, bg)
        if mode == "ppo":
            assert float(psnr(out["rgb"], ref["rgb"])) > min_psnr
            assert out["samples_per_ray"].float().mean() <= ref["samples_per_ray"].float().mean() + 1e-6
        if mode == "uniform":
            assert int(out["samples_per_ray"].max()) == m["sampler"]["n_bins"]


def test_reexport_over_a_bundle_and_refuse_other_folders(tiny_ppo_run, tmp_path):
    out = tmp_path / "b"
    export_run(tiny_ppo_run, out)
    export_run(tiny_ppo_run, out)  # a bundle folder may be overwritten
    m = json.loads((out / "manifest.json").read_text())
    m["format_version"] = 1
    (out / "manifest.json").write_text(json.dumps(m))
    export_run(tiny_ppo_run, out)  # so may an older bundle
    assert read_manifest(out)["format_version"] == FORMAT_VERSION
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep me")
    with pytest.raises(Exception, match="is not a ppo-nerf-web bundle"):
        export_run(tiny_ppo_run, other)
    (other / "manifest.json").write_text('{"name": "some web app"}')  # a PWA's manifest is not ours
    with pytest.raises(Exception, match="is not a ppo-nerf-web bundle"):
        export_run(tiny_ppo_run, other)
    assert (other / "mine.txt").read_text() == "keep me" and not (other / "index.html").exists()


def test_corrupt_bundles_name_the_file(bundle, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(bundle, b)
    data = bytearray((b / "weights.bin").read_bytes())
    data[100] ^= 0xFF
    (b / "weights.bin").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"weights\.bin: SHA-256"):
        load_bundle(b)
    (b / "weights.bin").write_bytes(bytes(data[:-10]))
    with pytest.raises(BundleError, match="truncated"):
        load_bundle(b)
    m = json.loads((b / "manifest.json").read_text())
    m["format"] = "other"
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: not a ppo-nerf-web v3 manifest"):
        load_bundle(b)
    (b / "manifest.json").write_text("{broken")
    with pytest.raises(BundleError, match="malformed JSON"):
        load_bundle(b)
    (b / "manifest.json").write_text("[1]")
    with pytest.raises(BundleError, match="not a JSON object"):
        load_bundle(b)
    (b / "manifest.json").write_text('{"format": "ppo-nerf-web", "format_version": 3}')
    with pytest.raises(BundleError, match="incomplete manifest"):
        load_bundle(b)
    with pytest.raises(BundleError, match="sampler 'ppo' is not in this bundle"):
        m = json.loads((bundle / "manifest.json").read_text())
        from ppo_nerf.web.bundle import build_model
        m["sampler"]["modes"] = ["uniform"]
        build_model(m, {}, "ppo")


def test_v1_bundle_gets_a_one_line_message(bundle_f16, tmp_path, capsys):
    b = tmp_path / "old"
    shutil.copytree(bundle_f16, b)
    m = json.loads((b / "manifest.json").read_text())
    m["format_version"] = 1
    m["source"]["run"] = "/somewhere/run"
    (b / "manifest.json").write_text(json.dumps(m))
    for read in (read_manifest, check_bundle, load_bundle):
        with pytest.raises(BundleError) as e:
            read(b)
        msg = str(e.value)
        assert msg.startswith(f"{b / 'manifest.json'}: a ppo-nerf-web bundle of format version 1") and "\n" not in msg
        assert "this version reads v3: re-export it with `ppo-nerf export" in msg
    assert main(["view", "--bundle", str(b)]) == 2
    err = capsys.readouterr().err.strip()
    assert "format version 1" in err and "re-export" in err and len(err.splitlines()) == 1


def test_cli_export_and_errors(tiny_ppo_run, tmp_path, capsys):
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "MiB in all" in out and "weights.bin" in out and "viewer modes: ppo, occupancy, uniform" in out
    assert "(q8)" in out and "gzipped" in out
    m = read_manifest(tmp_path / "b")
    assert m["precision"] == "q8" and "run" not in m["source"]
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "b"), "--precision", "f16",
                 "--include-source"]) == 0
    assert "(f16)" in capsys.readouterr().out
    m = read_manifest(tmp_path / "b")
    assert m["precision"] == "f16" and m["tensors"]["field.encoding.params"]["dtype"] == "float16"
    assert m["source"]["run"] == str(tiny_ppo_run.resolve()) and "field.encoding.params.scale" not in m["tensors"]
    with pytest.raises(SystemExit):
        main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "c"), "--precision", "q4"])
    assert "invalid choice: 'q4'" in capsys.readouterr().err
    with pytest.raises(PPONeRFError, match="--precision must be one of q8, f16, got 'q4'"):
        export_run(tiny_ppo_run, tmp_path / "d", precision="q4")
    assert not (tmp_path / "d").exists()
    assert main(["export", "--run", str(tmp_path / "nope"), "--output", str(tmp_path / "c")]) == 2
    assert "run folder not found" in capsys.readouterr().err
    assert main(["view", "--bundle", str(tmp_path / "nope")]) == 2
    assert "nope: bundle folder not found" in capsys.readouterr().err
    (tmp_path / "b" / "weights.bin").write_bytes(b"short")
    assert main(["view", "--bundle", str(tmp_path / "b")]) == 2
    assert "weights.bin: 5 bytes, the manifest says" in capsys.readouterr().err


def test_bundle_for_run_reexports_when_stale(tiny_ppo_run, tmp_path):
    from ppo_nerf.web.live import bundle_for_run

    run = tmp_path / "run"
    shutil.copytree(tiny_ppo_run, run)
    shutil.rmtree(run / "bundle", ignore_errors=True)
    b = bundle_for_run(run, quiet=True)
    assert (b / "manifest.json").is_file()
    first = (b / "manifest.json").stat().st_mtime_ns
    bundle_for_run(run, quiet=True)  # up to date: not written again
    assert (b / "manifest.json").stat().st_mtime_ns == first
    m = json.loads((b / "manifest.json").read_text())
    m["format_version"] = 1
    (b / "manifest.json").write_text(json.dumps(m))
    bundle_for_run(run, quiet=True)  # an older format: exported again
    assert read_manifest(b)["format_version"] == FORMAT_VERSION


def test_train_view_serves_a_live_bundle(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(tiny_scene), "--preset", "ngp-occ", "--max-steps", "20", "--device", "cpu",
                 "--log2-hashmap-size", "12", "--view", "--no-browser", "--port", "0", "--output", str(run)]) == 0
    out = capsys.readouterr().out
    assert "live viewer: http://127.0.0.1:" in out and "live viewer stopped" in out
    m = read_manifest(run / "live-bundle")
    assert m["live"] is False and m["source"]["step"] == 20  # the last export comes from the saved checkpoint
    assert "run" not in m["source"] and m["precision"] == "q8"
    assert m["sampler"]["modes"] == ["occupancy", "uniform"]


@pytest.mark.parametrize("name, modes", [("ppo-nerf", ["ppo", "occupancy", "uniform"]), ("ppo-nerf-paper", ["ppo", "uniform"]),
                                         ("ppo-capture", ["ppo", "occupancy", "uniform"]),
                                         ("ngp-occ", ["occupancy", "uniform"]), ("ngp-uniform", ["uniform"])])
def test_modes_follow_the_sampler(name, modes):
    from ppo_nerf.configs import preset
    from ppo_nerf.pipeline import build_model
    from ppo_nerf.web.model_state import bundle_config, bundle_grid, bundle_state, modes_of

    cfg = preset(name)
    cfg.model.ngp.grid.log2_hashmap_size = 12
    model = build_model(cfg, torch.tensor([[-1.0] * 3, [1.0] * 3]))
    grid = bundle_grid(model)
    bundled, state = bundle_config(model, grid), bundle_state(model, grid)
    assert modes_of(bundled) == modes and bundled.sampler.kind == modes[0]
    assert ("grid.binary" in state) == (name != "ngp-uniform")
    assert ("agent.actor.0.weight" in state) == name.startswith("ppo")


@pytest.mark.parametrize("name", ["ppo-nerf", "ppo-capture", "ppo-nerf-paper", "ngp-occ", "ngp-prop", "ngp-uniform"])
def test_tensors_are_named_as_the_bundle_models_state_dict(name):
    """The manifest's model config builds a model whose state_dict names every tensor of the bundle (the
    critic and a grid the model does not keep are the only differences), with the same shapes."""
    from ppo_nerf.configs import RunConfig, config_from_dict, config_to_dict, preset
    from ppo_nerf.pipeline import build_model
    from ppo_nerf.web.model_state import LEFT_OUT, bundle_config, bundle_grid, bundle_state

    cfg = preset(name)
    cfg.model.ngp.grid.log2_hashmap_size = 12
    cfg.model.ngp.appearance_dim, cfg.model.ngp.appearance_images = 4, 3  # folded away in the bundle
    model = build_model(cfg, torch.tensor([[-1.0] * 3, [1.0] * 3]))
    grid = bundle_grid(model)
    state = bundle_state(model, grid)
    bundled = config_from_dict(type(cfg.model), json.loads(json.dumps(config_to_dict(bundle_config(model, grid)))))
    rebuilt = build_model(RunConfig(model=bundled), torch.tensor([[-1.0] * 3, [1.0] * 3])).state_dict()
    kept = {k for k in rebuilt if not k.startswith(LEFT_OUT)}
    assert kept - set(state) <= {"grid.occs"}  # the opacities default to the bits
    # only the all-occupied grid of an agent that reads none (ppo-nerf-paper) is the viewer's alone
    assert set(state) - kept == ({"grid.binary"} if name == "ppo-nerf-paper" else set())
    for k in kept & set(state):
        assert rebuilt[k].shape == state[k].shape, k
    assert bundled.ngp.appearance_dim == 0 and bundled.ngp.precision == "fp32"


# ----------------------------------------------------------------------------- found by tests/test_fuzz.py


def _edited(bundle, tmp_path, edit):
    """A copy of ``bundle`` whose manifest went through ``edit(manifest)``."""
    b = tmp_path / "b"
    shutil.copytree(bundle, b)
    m = json.loads((b / "manifest.json").read_text())
    edit(m)
    (b / "manifest.json").write_text(json.dumps(m))
    return b


def _bundle_error(b, mode=None) -> str:
    with pytest.raises(BundleError) as e:
        load_bundle(b, mode)
    msg = str(e.value)
    assert "\n" not in msg and str(b) in msg, msg
    return msg


def _set_in(path: str, value):
    def edit(m):
        *parents, leaf = path.split("/")
        for k in parents:
            m = m[k]
        m[leaf] = value
    return edit


@pytest.mark.parametrize("edit, words", [
    (_set_in("tensors/agent.actor.0.bias/shape", [10 ** 30]), "runs past the end"),  # was OverflowError (np.frombuffer)
    (_set_in("tensors/agent.actor.0.bias/dtype", "object"), "is not a dtype"),
    (_set_in("tensors/agent.actor.0.bias/offset", 10 ** 9), "runs past the end of the file"),
    (_set_in("tensors", []), "'tensors' is not a JSON object"),  # was AttributeError: 'list' has no 'items'
    (_set_in("tensors/agent.actor.0.bias/shape", [1]), "is [1], a model of the manifest's config has [128]"),
    # the builders' own errors named no file
    (_set_in("model/ngp/hidden_dim", 32), "manifest.json: tensor 'field.density_mlp.0.weight' is [64, 32], a model"),
    (_set_in("model/ngp/grid/n_levels", 10 ** 7), "n_levels 10000000 does not fit the table"),  # was a 10^7-level layout
    (_set_in("model/sampler/ppo/hidden_layers", 10 ** 6), "hidden_layers 1000000 does not match"),  # was 10^6 layers
    # 2^33 cells (34 GB of opacities, 8.6 GB of bits) were allocated before the sizes were compared
    (_set_in("model/sampler/ppo/occupancy/resolution", 2 ** 11), "tensor 'grid.binary' is [32768], a model of the manifest's config has [8589934592]"),
    (_set_in("model/sampler/kind", "magic"), "model: not a model config this version reads"),
    (_set_in("tensors/grid.binary/storage/count", 10 ** 12), "bits do not fit its"),
    (_set_in("tensors/field.density_mlp.0.weight/storage", {"scheme": "bits", "count": 1}), "bits do not fit its"),
], ids=["huge shape", "object dtype", "offset past the end", "tensors a list", "broadcast bias", "layer width",
        "many levels", "many layers", "huge grid", "config type", "bit count", "storage of a float"])
def test_bundle_errors_found_by_fuzzing(bundle, tmp_path, edit, words):
    msg = _bundle_error(_edited(bundle, tmp_path, edit), "ppo")
    assert words in msg, msg


def test_bundle_mode_and_weights_file_errors_name_the_manifest(bundle, tmp_path):
    assert "manifest.json: sampler 'nerf' is not in this bundle" in _bundle_error(bundle, "nerf")  # named no file
    b = _edited(bundle, tmp_path, _set_in("weights/file", 5))
    with pytest.raises(BundleError, match=r"manifest\.json: weights file 5 must be a plain file name"):
        read_manifest(b)  # was TypeError: expected str, bytes or os.PathLike object, not int
