"""The web bundle: manifest contract, weights round trip, the PyTorch reference renderer, errors."""

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import single_camera
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bundle import BundleError, load_bundle, read_manifest
from ppo_nerf.web.export import ALIGN, export_run, pack_bits


@pytest.fixture(scope="module")
def bundle(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / "b"
    export_run(tiny_ppo_run, out)
    return out


def test_manifest_contract(bundle):
    m = read_manifest(bundle)
    assert m["format"] == "ppo-nerf-web" and m["format_version"] == 1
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
    for name, t in m["tensors"].items():
        assert t["offset"] % ALIGN == 0
        assert t["nbytes"] == int(np.prod(t["shape"])) * np.dtype(t["dtype"]).itemsize
        assert t["dtype"] == ("uint8" if name.startswith("grid.") else "float16")
    r = m["sampler"]["occupancy"]["resolution"]
    assert m["tensors"]["grid.occupied"]["shape"] == [r ** 3 // 8]
    assert m["tensors"]["field.encoding.params"]["shape"] == [m["field"]["grid"]["n_rows"], 2]
    for f in ("index.html", "main.js", "renderer.js", "shaders.js", "camera.js", "gl.js", "loader.js", "style.css"):
        assert (bundle / f).is_file(), f


def test_bitfield_order():
    bits = torch.zeros(16, dtype=torch.bool)
    bits[0] = bits[9] = True
    assert pack_bits(bits).tolist() == [1, 2]  # cell c is bit c & 7 of byte c >> 3


def test_bundle_renders_like_the_run(tiny_ppo_run, bundle):
    """float16 weights and uint8 grid opacities barely change the image; early termination only drops samples."""
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    m = read_manifest(bundle)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 24, 20, m["camera"]["fov_x"])
    bg = torch.ones(3)
    ref = render_view(model, cam, 0, model.field.aabb, bg)
    for mode in ("ppo", "occupancy", "uniform"):
        _, bm = load_bundle(bundle, mode)
        out = render_view(bm, cam, 0, bm.field.aabb, bg)
        if mode == "ppo":
            assert float(psnr(out["rgb"], ref["rgb"])) > 40.0
            assert out["samples_per_ray"].float().mean() <= ref["samples_per_ray"].float().mean() + 1e-6
        if mode == "uniform":
            assert int(out["samples_per_ray"].max()) == m["sampler"]["n_bins"]


def test_reexport_over_a_bundle_and_refuse_other_folders(tiny_ppo_run, tmp_path):
    out = tmp_path / "b"
    export_run(tiny_ppo_run, out)
    export_run(tiny_ppo_run, out)  # a bundle folder may be overwritten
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
    m["format_version"] = 99
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: not a ppo-nerf-web v1"):
        load_bundle(b)
    (b / "manifest.json").write_text("{broken")
    with pytest.raises(BundleError, match="malformed JSON"):
        load_bundle(b)
    (b / "manifest.json").write_text("[1]")
    with pytest.raises(BundleError, match="not a JSON object"):
        load_bundle(b)
    (b / "manifest.json").write_text('{"format": "ppo-nerf-web", "format_version": 1}')
    with pytest.raises(BundleError, match="incomplete manifest"):
        load_bundle(b)
    with pytest.raises(BundleError, match="sampler 'ppo' is not in this bundle"):
        m = json.loads((bundle / "manifest.json").read_text())
        from ppo_nerf.web.bundle import build_sampler
        m["sampler"]["modes"] = ["uniform"]
        build_sampler(m, {}, "ppo")


def test_cli_export_and_errors(tiny_ppo_run, tmp_path, capsys):
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "MiB in all" in out and "weights.bin" in out and "viewer modes: ppo, occupancy, uniform" in out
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


def test_train_view_serves_a_live_bundle(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(tiny_scene), "--preset", "ngp-occ", "--max-steps", "20", "--device", "cpu",
                 "--log2-hashmap-size", "12", "--view", "--no-browser", "--port", "0", "--output", str(run)]) == 0
    out = capsys.readouterr().out
    assert "live viewer: http://127.0.0.1:" in out and "live viewer stopped" in out
    m = read_manifest(run / "live-bundle")
    assert m["live"] is False and m["source"]["step"] == 20  # the last export comes from the saved checkpoint
    assert m["sampler"]["modes"] == ["occupancy", "uniform"]


@pytest.mark.parametrize("name, modes", [("ppo-nerf", ["ppo", "occupancy", "uniform"]), ("ppo-nerf-paper", ["ppo", "uniform"]),
                                         ("ngp-occ", ["occupancy", "uniform"]), ("ngp-uniform", ["uniform"])])
def test_modes_follow_the_sampler(name, modes):
    from ppo_nerf.configs import preset
    from ppo_nerf.pipeline import build_model
    from ppo_nerf.web.export import build_bundle_tensors

    cfg = preset(name)
    cfg.model.ngp.grid.log2_hashmap_size = 12
    _, sampler, writer = build_bundle_tensors(build_model(cfg, torch.tensor([[-1.0] * 3, [1.0] * 3])), 1e-4)
    assert sampler["modes"] == modes and sampler["kind"] == modes[0]
    assert ("grid.occupied" in writer.tensors) == (name != "ngp-uniform")
    assert ("policy.0.weight" in writer.tensors) == name.startswith("ppo")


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
    (_set_in("tensors/policy.0.bias/shape", [10 ** 30]), "runs past the end"),  # was OverflowError (np.frombuffer)
    (_set_in("tensors/policy.0.bias/dtype", "object"), "is not a dtype"),
    (_set_in("tensors/policy.0.bias/offset", 10 ** 9), "runs past the end of the file"),
    (_set_in("tensors", []), "'tensors' is not a JSON object"),  # was AttributeError: 'list' has no 'items'
    (_set_in("tensors/policy.0.bias/shape", [1]), "the manifest's sizes make [128]"),  # was broadcast to 128 biases
    # the builders' own errors named no file
    (_set_in("field/density_mlp", ["field.density_mlp.0"]), "manifest.json: the manifest lists 1 layers"),
    (_set_in("field/grid/n_levels", 10 ** 7), "n_levels 10000000 does not fit the table"),  # was a 10^7-level layout
    (_set_in("sampler/ppo/hidden_layers", 10 ** 6), "hidden_layers 1000000 does not match"),  # was 10^6 layers built
    # 2^33 cells (34 GB of opacities, 8.6 GB of bits) were allocated before the sizes were compared
    (_set_in("sampler/occupancy/resolution", 2 ** 11), "is [32768], the manifest's sizes make [8589934592]"),
], ids=["huge shape", "object dtype", "offset past the end", "tensors a list", "broadcast bias", "layer count",
        "many levels", "many layers", "huge grid"])
def test_bundle_errors_found_by_fuzzing(bundle, tmp_path, edit, words):
    msg = _bundle_error(_edited(bundle, tmp_path, edit), "ppo")
    assert words in msg, msg


def test_bundle_mode_and_weights_file_errors_name_the_manifest(bundle, tmp_path):
    assert "manifest.json: sampler 'nerf' is not in this bundle" in _bundle_error(bundle, "nerf")  # named no file
    b = _edited(bundle, tmp_path, _set_in("weights/file", 5))
    with pytest.raises(BundleError, match=r"manifest\.json: weights file 5 must be a plain file name"):
        read_manifest(b)  # was TypeError: expected str, bytes or os.PathLike object, not int
