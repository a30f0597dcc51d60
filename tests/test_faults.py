"""Faults that must not cost a run: non-finite losses, a full disk, an unwritable folder; and the
exit codes every command keeps (0 done, 1 failure, 2 user error, 130/143 interrupted)."""

import errno
import json
import math

import pytest
import torch

import ppo_nerf.checkpoints as checkpoints
import ppo_nerf.engine.preflight as preflight
from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint, save_checkpoint
from ppo_nerf.cli import join_matrix_values, main
from ppo_nerf.engine.trainer import train
from ppo_nerf.errors import PPONeRFError, TrainingError
from ppo_nerf.models import NGPModel


def _nan_loss_at(monkeypatch, steps):
    """Makes the model's loss NaN at the given training steps (counted from 1)."""
    real = NGPModel.training_loss
    calls = {"n": 0}

    def loss(self, out, target):
        calls["n"] += 1
        value = real(self, out, target)
        return value * math.nan if calls["n"] in steps else value

    monkeypatch.setattr(NGPModel, "training_loss", loss)


def test_a_nan_loss_is_skipped_and_counted(tiny_scene, tmp_path, small_config, monkeypatch):
    _nan_loss_at(monkeypatch, {3, 4})
    summary = train(small_config("ppo-nerf", tiny_scene, 10), tmp_path / "run", quiet=True)
    assert summary["steps"] == 10 and summary["skipped_steps"] == 2 and summary["stopped_by"] == "max_steps"
    state = read_checkpoint(list_checkpoints(tmp_path / "run")[-1])
    assert all(bool(torch.isfinite(v).all()) for v in state["model"].values() if v.is_floating_point())
    log = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    last = [r for r in log if "loss" in r][-1]
    assert last["step"] == 10 and last["skipped_steps"] == 2 and math.isfinite(last["loss"])


def test_a_persistent_nan_stops_the_run_with_the_checkpoint_intact(tiny_scene, tmp_path, small_config,
                                                                   monkeypatch, capsys):
    run = tmp_path / "run"
    _nan_loss_at(monkeypatch, set(range(7, 100)))
    cfg = small_config("ngp-occ", tiny_scene, 50, **{"train.checkpoint_every": 5, "train.max_nonfinite_steps": 4})
    with pytest.raises(TrainingError, match="4 non-finite losses or gradients in a row.*step-000000005.ckpt"):
        train(cfg, run, quiet=True)
    assert [p.name for p in list_checkpoints(run)] == ["step-000000005.ckpt"]
    assert read_checkpoint(list_checkpoints(run)[0])["step"] == 5
    assert json.loads((run / "train_summary.json").read_text())["stopped_by"] == "nonfinite"


class _InfiniteGradient(torch.autograd.Function):
    """Identity forward, infinite gradient backward: a finite loss whose gradient is not, as an
    exp that overflows only in the backward pass gives."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * math.inf


def test_a_non_finite_gradient_is_skipped(tiny_scene, tmp_path, small_config, monkeypatch):
    real = NGPModel.training_loss
    calls = {"n": 0}

    def loss(self, out, target):
        calls["n"] += 1
        value = real(self, out, target)
        return _InfiniteGradient.apply(value) if calls["n"] == 2 else value

    monkeypatch.setattr(NGPModel, "training_loss", loss)
    summary = train(small_config("ngp-uniform", tiny_scene, 4), tmp_path / "run", quiet=True)
    assert summary["skipped_steps"] == 1 and summary["steps"] == 4
    state = read_checkpoint(list_checkpoints(tmp_path / "run")[-1])
    assert all(bool(torch.isfinite(v).all()) for v in state["model"].values() if v.is_floating_point())


def test_the_gradient_guard_reads_the_largest_magnitude_and_every_non_finite_value():
    """_gradient_max_abs (aminmax per tensor) equals max |g| over all gradients, and is not finite
    where one element anywhere is NaN, inf or -inf: the first, middle and last of a vectorised
    reduction, a tail element, a one-element tensor. A parameter without a gradient is left out."""
    from ppo_nerf.engine.trainer import _gradient_max_abs

    gen = torch.Generator().manual_seed(0)
    params = [torch.nn.Parameter(torch.zeros(s)) for s in [(1,), (37,), (6000, 2), (64, 31), (3,)]]
    params[4].grad = None
    for q in params[:4]:
        q.grad = torch.randn(q.shape, generator=gen)
    opt = torch.optim.Adam(params)
    expected = max(q.grad.abs().max().item() for q in params[:4])
    assert _gradient_max_abs(opt).dtype == torch.float64
    assert _gradient_max_abs(opt).item() == pytest.approx(expected)
    params[1].grad[5] = -1e30  # a large negative one is the largest magnitude
    assert _gradient_max_abs(opt).item() == pytest.approx(1e30)
    params[1].grad[5] = 0.0
    for q in params[:4]:
        flat = q.grad.view(-1)
        for pos in sorted({0, flat.numel() // 2, flat.numel() - 1}):
            for bad in (math.nan, math.inf, -math.inf):
                kept = flat[pos].item()
                flat[pos] = bad
                assert not math.isfinite(_gradient_max_abs(opt).item()), (tuple(q.shape), pos, bad)
                flat[pos] = kept
    assert math.isfinite(_gradient_max_abs(opt).item())


def test_never_a_checkpoint_with_non_finite_values(tmp_path):
    with pytest.raises(TrainingError, match="non-finite values in w"):
        save_checkpoint(tmp_path, {"model": {"w": torch.tensor([1.0, math.nan])}}, 1)
    assert list_checkpoints(tmp_path) == []


def test_a_full_disk_keeps_the_previous_checkpoint(tiny_scene, tmp_path, small_config, monkeypatch, capsys):
    run = tmp_path / "run"
    real = checkpoints.atomic_write
    calls = {"n": 0}

    def full_disk_after_the_first(path, write, durable=True):
        if str(path).endswith(".ckpt"):
            calls["n"] += 1
            if calls["n"] > 1:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, write, durable)

    monkeypatch.setattr(checkpoints, "atomic_write", full_disk_after_the_first)
    cfg = small_config("ngp-uniform", tiny_scene, 9, **{"train.checkpoint_every": 3})
    with pytest.raises(TrainingError, match="disk full.*step-000000003.ckpt is kept"):
        train(cfg, run)
    err = capsys.readouterr().err
    assert "warning: could not write a checkpoint (disk full)" in err and "training goes on" in err
    assert [p.name for p in list_checkpoints(run)] == ["step-000000003.ckpt"]
    assert read_checkpoint(list_checkpoints(run)[0])["step"] == 3
    assert not list((run / "checkpoints").glob(".*.tmp"))

    monkeypatch.setattr(checkpoints, "atomic_write", real)
    code = main(["train", "--resume", str(run), "--device", "cpu"])
    assert code == 0 and read_checkpoint(list_checkpoints(run)[-1])["step"] == 9


def test_too_little_disk_is_reported_before_training(tiny_scene, tmp_path, monkeypatch, capsys):
    class Usage:
        total, used, free = 10 ** 9, 10 ** 9, 10 * 2 ** 20

    monkeypatch.setattr(preflight.shutil, "disk_usage", lambda path: Usage)
    code = main(["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--max-steps", "2",
                 "--log2-hashmap-size", "12", "--device", "cpu", "--output", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "10 MiB free" in err[0] and "checkpoints" in err[0]
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_an_unwritable_output_is_reported_before_training(tiny_scene, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    code = main(["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--max-steps", "2",
                 "--device", "cpu", "--output", str(blocker / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot write the run folder" in err[0] and "a-file" in err[0]


def test_exit_code_1_for_a_bug_with_one_line_and_the_traceback_on_request(tiny_scene, tmp_path, monkeypatch,
                                                                          capsys):
    def broken(*a, **k):
        raise RuntimeError("something inside broke\nsecond line")

    monkeypatch.setattr("ppo_nerf.engine.trainer.build_model", broken)
    argv = ["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--max-steps", "1", "--device", "cpu",
            "--output", str(tmp_path / "run")]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error: RuntimeError: something inside broke" in err[0] and "--debug" in err[0]
    with pytest.raises(RuntimeError):
        main(["--debug"] + argv)


@pytest.mark.parametrize("argv, code", [
    (["train", "--preset", "ngp-occ", "--output", "x"], 2),  # no --data
    (["train", "--data", "nowhere", "--preset", "ngp-occ", "--output", "x"], 2),
    (["eval", "--run", "nowhere", "--output", "x.json"], 2),
    (["export", "--run", "nowhere", "--output", "b"], 2),
    (["render", "--run", "nowhere", "--output", "x.png"], 2),
    (["view", "--run", "nowhere"], 2),
    (["bench", "--data", "nowhere", "--presets", "ngp-occ", "--output", "o"], 2),
])
def test_user_errors_exit_2_with_one_line(tmp_path, monkeypatch, capsys, argv, code):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and "Traceback" not in err[0]


def test_a_matrix_that_starts_with_a_minus_is_a_value():
    m = "-0.99 0.1 0 0 0 1 0 0 0 0 1 4 0 0 0 1"
    assert join_matrix_values(["render", "--c2w", m, "--width", "8"]) == ["render", f"--c2w={m}", "--width", "8"]
    assert join_matrix_values(["render", f"--c2w={m}"]) == ["render", f"--c2w={m}"]


def test_render_takes_a_negative_matrix_as_readme_shows(tiny_ppo_run, tmp_path, capsys):
    m = "-1 0 0 0  0 0 1 4  0 1 0 0  0 0 0 1"
    code = main(["render", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "v.png"), "--c2w", m,
                 "--width", "8", "--height", "8", "--fovx", "0.7", "--device", "cpu"])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "v.png").is_file()


def test_preflight_leaves_nothing_behind(tmp_path):
    preflight.check_output_folder(tmp_path / "ok", bytes_per_checkpoint=1, checkpoints=3)
    assert list((tmp_path / "ok").iterdir()) == []
