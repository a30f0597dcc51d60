"""--precision: parsing, detection of bf16 units and the fallback, the field in bf16, the resolved
choice saved in config.json and train_summary.json, and a resume across precisions refused."""

import json

import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.engine.trainer import train
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.fields import precision
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.pipeline import load_config
from ppo_nerf.space import SceneSpace

CPU = torch.device("cpu")


def test_cpuinfo_flags_are_read(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 amx_tile amx_bf16\n\nprocessor\t: 1\n")
    assert precision.cpu_bf16_flags(str(info)) == ["amx_bf16", "avx512_bf16"]
    info.write_text("flags\t\t: fpu sse avx2 fma\n")
    assert precision.cpu_bf16_flags(str(info)) == []
    assert precision.cpu_bf16_flags(str(tmp_path / "missing")) == []


def test_auto_resolves_from_the_detector(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)
    assert precision.resolve_precision("auto", CPU) == "bf16"
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    assert precision.resolve_precision("auto", CPU) == "fp32"  # the fallback: never emulated bf16
    assert precision.resolve_precision("fp32", CPU) == "fp32"


def test_auto_on_cuda_is_bf16_where_the_gpu_has_bf16_units(monkeypatch):
    cuda = torch.device("cuda")
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)  # the CPU's units do not matter on CUDA
    monkeypatch.setattr(precision, "cuda_has_bf16_units", lambda device: True)  # Ampere, Hopper
    assert precision.resolve_precision("auto", cuda) == "bf16"
    monkeypatch.setattr(precision, "cuda_has_bf16_units", lambda device: False)  # Volta, Turing
    assert precision.resolve_precision("auto", cuda) == "fp32"
    assert precision.resolve_precision("fp32", cuda) == "fp32"
    if not torch.cuda.is_available():
        monkeypatch.undo()
        assert precision.cuda_has_bf16_units(cuda) is False  # no CUDA: no units, no error


def test_tf32_is_allowed_on_cuda_only(monkeypatch):
    matmul = torch.backends.cuda.matmul
    name = "fp32_precision" if hasattr(matmul, "fp32_precision") else "allow_tf32"
    before = getattr(matmul, name)
    try:
        precision.allow_tf32(CPU)
        assert getattr(matmul, name) == before  # a CPU run changes no matmul setting
        precision.allow_tf32(torch.device("cuda"))
        assert getattr(matmul, name) in ("tf32", True)
    finally:
        setattr(matmul, name, before)


def test_bf16_without_units_is_kept_with_a_warning(monkeypatch, caplog):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    with caplog.at_level("WARNING"):
        assert precision.resolve_precision("bf16", CPU) == "bf16"
    assert any("emulated" in r.getMessage() for r in caplog.records)


def test_bad_precision_is_a_user_error(capsys, tmp_path):
    with pytest.raises(PPONeRFError, match="fp16"):
        precision.resolve_precision("fp16", CPU)
    with pytest.raises(SystemExit) as e:
        main(["train", "--data", str(tmp_path), "--preset", "ngp-occ", "--output", str(tmp_path / "r"),
              "--precision", "fp16"])
    assert e.value.code == 2 and "--precision" in capsys.readouterr().err


def test_unresolved_auto_field_runs_fp32():
    assert precision.compute_dtype("auto") == torch.float32
    assert precision.compute_dtype("bf16") == torch.bfloat16


@pytest.mark.parametrize("backend", ["cpp", "fused", "torch"])
def test_bf16_field_is_close_to_fp32_and_its_gradients_are_fp32(backend):
    torch.manual_seed(0)
    grid = HashGridConfig(log2_hashmap_size=12, max_resolution=64, init_scale=0.5)
    space = SceneSpace(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    f32 = NGPField(NGPFieldConfig(grid=grid, precision="fp32", mlp_backend=backend), space)
    b16 = NGPField(NGPFieldConfig(grid=grid, precision="bf16", mlp_backend=backend), space)
    b16.load_state_dict(f32.state_dict())
    x, d = torch.rand(512, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(512, 3), dim=-1)
    out = [f(x, d) for f in (f32, b16)]
    for a, b in zip(*out):
        assert b.dtype == torch.float32  # rendering gets fp32
        a, b = a.detach(), b.detach()
        assert float((a - b).abs().max()) < 0.05 * float(a.abs().max()) + 1e-3
    assert not torch.equal(out[0][1], out[1][1])  # bf16 did run
    sum(o.sum() for o in out[1]).backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in b16.parameters())


def test_auto_is_saved_resolved_and_resume_across_precisions_is_refused(tiny_scene, tmp_path, small_config,
                                                                        monkeypatch, capsys):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)
    run = tmp_path / "run"
    summary = train(small_config("ngp-occ", tiny_scene, 3, **{"model.ngp.precision": "auto"}), run, quiet=True)
    assert load_config(run).model.ngp.precision == "bf16" and summary["precision"] == "bf16"
    assert json.loads((run / "train_summary.json").read_text())["precision"] == "bf16"
    assert summary["steps_per_second"] > 0
    code = main(["train", "--resume", str(run), "--precision", "fp32", "--max-steps", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "precision bf16" in err[0], err
    # auto (or nothing) keeps the run's own, even on a machine that would pick fp32
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    assert main(["train", "--resume", str(run), "--precision", "auto", "--max-steps", "4", "--device", "cpu"]) == 0
    assert load_config(run).model.ngp.precision == "bf16"


def test_resume_of_a_run_from_before_precision_trains_fp32(tiny_scene, tmp_path, small_config, monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)
    run = tmp_path / "run"
    train(small_config("ngp-occ", tiny_scene, 2), run, quiet=True)
    cfg = json.loads((run / "config.json").read_text())
    del cfg["model"]["ngp"]["precision"], cfg["model"]["ngp"]["mlp_backend"]  # as such runs saved it
    (run / "config.json").write_text(json.dumps(cfg))
    assert main(["train", "--resume", str(run), "--max-steps", "3", "--device", "cpu"]) == 0
    assert load_config(run).model.ngp.precision == "fp32"
