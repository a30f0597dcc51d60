"""The command line: user mistakes give one clear line and a non-zero exit, never a traceback."""

import subprocess
import sys

import pytest
import torch

from ppo_nerf.cli import main


def run_cli(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line_error(err: str) -> str:
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_python_m_ppo_nerf_help():
    r = subprocess.run([sys.executable, "-m", "ppo_nerf", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    for cmd in ("make-scene", "train", "eval", "render", "demo"):
        assert cmd in r.stdout


def test_missing_dataset(capsys, tmp_path):
    code, _, err = run_cli(capsys, "train", "--data", str(tmp_path / "nope"), "--preset", "ngp-occ",
                           "--output", str(tmp_path / "run"))
    assert code != 0
    assert "nope" in one_line_error(err)


def test_eval_missing_run(capsys, tmp_path):
    code, _, err = run_cli(capsys, "eval", "--run", str(tmp_path / "norun"), "--output", str(tmp_path / "m.json"))
    assert code != 0 and "norun" in one_line_error(err)


@pytest.fixture
def trained_run(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    code = main(["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--max-steps", "2", "--device", "cpu",
                 "--output", str(run)])
    assert code == 0
    capsys.readouterr()  # the training log is not part of what the tests read
    return run


def test_corrupt_checkpoint_named_in_error(capsys, trained_run, tmp_path):
    ckpt = sorted((trained_run / "checkpoints").glob("*.ckpt"))[-1]
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 3])  # truncated
    code, _, err = run_cli(capsys, "eval", "--run", str(trained_run), "--output", str(tmp_path / "m.json"), "--device", "cpu")
    line = one_line_error(err)
    assert code != 0 and ckpt.name in line and "corrupt" in line


def test_malformed_config_named_in_error(capsys, trained_run, tmp_path):
    (trained_run / "config.json").write_text("{ not json")
    code, _, err = run_cli(capsys, "render", "--run", str(trained_run), "--output", str(tmp_path / "x.png"))
    line = one_line_error(err)
    assert code != 0 and "config.json" in line and "line 1" in line


def test_train_refuses_to_overwrite_a_run(capsys, trained_run, tiny_scene):
    before = {p.name: p.stat().st_mtime for p in (trained_run / "checkpoints").iterdir()}
    code, _, err = run_cli(capsys, "train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--max-steps", "1",
                           "--output", str(trained_run))
    assert code != 0 and "--overwrite" in one_line_error(err)
    assert {p.name: p.stat().st_mtime for p in (trained_run / "checkpoints").iterdir()} == before


def test_train_overwrite_starts_clean(capsys, tiny_scene, tmp_path):
    """An --overwrite of a run with more steps leaves none of its checkpoints: eval reads the new run's step."""
    import json

    run = tmp_path / "run"
    base = ["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--device", "cpu", "--output", str(run)]
    assert run_cli(capsys, *base, "--max-steps", "4", "--checkpoint-seconds", "1e-6")[0] == 0
    assert len(list((run / "checkpoints").glob("*.ckpt"))) >= 2
    assert run_cli(capsys, *base, "--max-steps", "2", "--overwrite")[0] == 0
    assert [p.name for p in (run / "checkpoints").glob("*.ckpt")] == ["step-000000002.ckpt"]
    assert all(json.loads(line).get("step", 0) <= 2 for line in (run / "train_log.jsonl").read_text().splitlines()
               if "summary" not in line)
    out = tmp_path / "eval.json"
    code, _, err = run_cli(capsys, "eval", "--run", str(run), "--output", str(out), "--device", "cpu",
                           "--max-views", "1", "--no-images")
    assert code == 0, err
    assert json.loads(out.read_text())["step"] == 2


@pytest.mark.parametrize("c2w,words", [("1 2 3", "16"), ("a b c d e f g h i j k l m n o p", "16"),
                                       (" ".join(["nan"] * 16), "finite")])
def test_bad_camera_flags(capsys, trained_run, tmp_path, c2w, words):
    code, _, err = run_cli(capsys, "render", "--run", str(trained_run), "--output", str(tmp_path / "x.png"),
                           "--c2w", c2w, "--device", "cpu")
    assert code != 0 and words in one_line_error(err)


@pytest.mark.parametrize("c2w, words", [
    ("1e39 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "float32"),  # was a finite float64 and an infinite camera
    (" ".join(["0"] * 16), "singular rotation"),  # was accepted: every ray direction NaN
], ids=["beyond float32", "singular"])
def test_parse_c2w_found_by_fuzzing(c2w, words):
    from ppo_nerf.errors import PPONeRFError
    from ppo_nerf.eval.render import parse_c2w

    with pytest.raises(PPONeRFError, match=words):
        parse_c2w(c2w)
    assert parse_c2w("1 0 0 0, 0 1 0 0, 0 0 1 4, 0 0 0 1")[2, 3] == 4.0


def test_render_unknown_suffix(capsys, trained_run, tmp_path):
    code, _, err = run_cli(capsys, "render", "--run", str(trained_run), "--output", str(tmp_path / "x.txt"))
    assert code != 0 and ".txt" in one_line_error(err)


def test_cuda_requested_without_cuda(capsys, tiny_scene, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    code, _, err = run_cli(capsys, "train", "--data", str(tiny_scene), "--preset", "ngp-occ", "--device", "cuda",
                           "--output", str(tmp_path / "run"))
    assert code != 0 and "CUDA" in one_line_error(err)


COMPUTING = {"train", "eval", "samplers", "render", "export", "bench", "demo"}
"""The commands that run the model, each with --device (README: "Every command that runs the model")."""


def test_every_command_that_runs_the_model_takes_device_and_the_readme_says_which():
    import argparse
    from pathlib import Path

    from ppo_nerf.cli import make_parser

    sub = next(a for a in make_parser()._actions if isinstance(a, argparse._SubParsersAction))
    with_device = {name for name, p in sub.choices.items() if any("--device" in a.option_strings for a in p._actions)}
    assert with_device == COMPUTING
    readme = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    claim = readme[readme.index("Every command that runs the model takes"):][:700]
    for name in sub.choices:  # each command named in the sentence, with or without --device as it is
        assert f"`{name}`" in claim, name
    assert "The other three run no model and take none: `make-scene`" in claim
    assert len(sub.choices) == len(COMPUTING) + 3


def test_export_device_without_cuda_is_one_line(capsys, trained_run, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    code, _, err = run_cli(capsys, "export", "--run", str(trained_run), "--output", str(tmp_path / "b"),
                           "--format", "baked", "--device", "cuda")
    assert code == 2 and "CUDA" in one_line_error(err)


def test_make_scene_cli(capsys, tmp_path):
    code, out, _ = run_cli(capsys, "make-scene", "--output", str(tmp_path / "s"), "--resolution", "16", "--views", "4")
    assert code == 0 and (tmp_path / "s" / "transforms_train.json").is_file()


def test_coarse_to_fine_flag_sets_the_field():
    from ppo_nerf.cli import make_parser
    from ppo_nerf.commands import build_train_config

    base = ["train", "--data", "x", "--preset", "ngp-capture", "--output", "y"]
    assert build_train_config(make_parser().parse_args(base)).model.ngp.coarse_to_fine == 0.5  # the preset's
    cfg = build_train_config(make_parser().parse_args(base + ["--coarse-to-fine", "0"]))
    assert cfg.model.ngp.coarse_to_fine == 0.0
    occ = ["train", "--data", "x", "--preset", "ngp-occ", "--output", "y"]
    assert build_train_config(make_parser().parse_args(occ)).model.ngp.coarse_to_fine == 0.0
    cfg = build_train_config(make_parser().parse_args(occ + ["--coarse-to-fine", "0.5"]))
    assert cfg.model.ngp.coarse_to_fine == 0.5


@pytest.mark.parametrize("preset, flag, value, bad, key, default, expected", [
    ("ngp-capture", "--color-basis", "opponent", "hsv", "model.ngp.color_basis", "rgb", "opponent"),
    ("ngp-capture", "--chroma-loss", "3", "-1", "train.chroma_loss", 0.0, 3.0),
    ("ngp-occ", "--distortion-loss", "0.002", "-1", "train.distortion_loss", 0.0, 0.002),
    ("ngp-occ", "--lr-final-factor", "0.3", "0", "train.lr_final_factor", 0.03, 0.3),
    ("nerf", "--lr-final-factor", "1", "1.5", "train.lr_final_factor", 0.1, 1.0),
])
def test_a_loss_or_colour_flag_sets_its_config_and_refuses_a_bad_value(capsys, preset, flag, value, bad, key,
                                                                          default, expected):
    from ppo_nerf.cli import make_parser
    from ppo_nerf.commands import build_train_config

    def read(cfg):
        for part in key.split("."):
            cfg = getattr(cfg, part)
        return cfg

    base = ["train", "--data", "x", "--preset", preset, "--output", "y"]
    assert read(build_train_config(make_parser().parse_args(base))) == default
    assert read(build_train_config(make_parser().parse_args(base + [flag, value]))) == expected
    with pytest.raises(SystemExit) as e:
        main([*base, flag, bad])
    assert e.value.code == 2 and flag in capsys.readouterr().err


def test_hash_grid_flags_on_the_nerf_preset_are_one_line(capsys):
    for flags, words in ((["--coarse-to-fine", "0.5"], "--coarse-to-fine"), (["--appearance-dim", "4"], "--appearance-dim"),
                         (["--color-basis", "opponent"], "--color-basis")):
        code, _, err = run_cli(capsys, "train", "--data", "x", "--preset", "nerf", "--output", "y", *flags)
        assert code != 0 and len(err.strip().splitlines()) == 1 and words in err and "'nerf'" in err, err


@pytest.mark.parametrize("preset, key", [("ngp-capture", "model.sampler.occupancy.cull_unseen"),
                                         ("ppo-capture", "model.sampler.ppo.occupancy.cull_unseen"),
                                         ("ngp-occ", "model.sampler.occupancy.cull_unseen")])
def test_cull_unseen_flag_sets_the_grid_the_preset_has(preset, key):
    from ppo_nerf.cli import make_parser
    from ppo_nerf.commands import _get, build_train_config

    base = ["train", "--data", "x", "--preset", preset, "--output", "y"]
    assert _get(build_train_config(make_parser().parse_args(base)), key) is False  # off in every preset
    for flag, expected in (("--cull-unseen", True), ("--no-cull-unseen", False)):
        assert _get(build_train_config(make_parser().parse_args(base + [flag])), key) is expected


def test_cull_unseen_cannot_change_on_resume(capsys, tmp_path):
    from ppo_nerf.configs import preset
    from ppo_nerf.pipeline import save_config

    cfg = preset("ngp-capture")
    cfg.data = str(tmp_path)
    save_config(tmp_path / "run", cfg)
    code, _, err = run_cli(capsys, "train", "--resume", str(tmp_path / "run"), "--cull-unseen")
    assert code != 0 and "--cull-unseen False; it cannot change on resume" in err
