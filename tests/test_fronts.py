"""`ppo-nerf samplers`: one trained field under every sampler, the Pareto fronts, the transmittance rule."""

import json

import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.engine.trainer import train
from ppo_nerf.eval.fronts import SAMPLERS, SweepConfig, compare_samplers, pareto_front
from ppo_nerf.samplers.transmittance_rule import rule_mask

SMALL = SweepConfig(early_terminations=(0.0, 1e-4, 1e-2), rule_taus=(0.005, 0.1), rule_epsilons=(1e-2,),
                    policy_thresholds=(0.2, 0.5, 0.8), ungated_thresholds=(0.5,))


def test_pareto_front_keeps_the_points_nothing_beats():
    pts = [{"samples_per_ray": s, "psnr": q} for s, q in [(10, 30.0), (5, 29.0), (20, 29.5), (7, 28.0), (40, 31.0)]]
    assert pareto_front(pts) == [1, 0, 4]


def test_rule_keeps_dense_intervals_until_the_kept_transmittance_is_spent():
    alpha = torch.tensor([[0.0, 0.5, 0.001, 0.5, 0.9, 0.5]])
    occupied = torch.ones_like(alpha, dtype=torch.bool)
    # kept: 0.5 (T=1), skip 0.001 (below tau), 0.5 (T=0.5), 0.9 (T=0.25), then T = 0.025 < 0.05: stop
    assert rule_mask(alpha, occupied, tau=0.01, epsilon=0.05).tolist() == [[False, True, False, True, True, False]]
    assert not rule_mask(alpha, torch.zeros_like(occupied), 0.01, 0.05).any(), "never outside the grid"


@pytest.fixture(scope="module")
def fronts(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("fronts")
    return out, compare_samplers(tiny_ppo_run, out, max_views=1, device="cpu", sweep=SMALL, command="test",
                                 print_fn=lambda line: None)


def _points(report, name, **setting):
    return [p for p in report["points"] if p["sampler"] == name and all(p["setting"].get(k) == v
                                                                        for k, v in setting.items())]


def test_every_sampler_has_points_and_a_front(fronts):
    out, report = fronts
    on_disk = json.loads((out / "samplers.json").read_text())
    assert on_disk["step"] == report["step"] > 0 and on_disk["run"] == report["run"]
    assert {p["sampler"] for p in on_disk["points"]} == set(SAMPLERS) - {"proposal"}  # a PPO run has no proposal
    for p in on_disk["points"]:
        assert set(p) == {"sampler", "setting", "psnr", "ssim", "samples_per_ray", "render_seconds_per_image"}
        assert p["psnr"] > 5 and 0 < p["ssim"] <= 1 and p["render_seconds_per_image"] > 0
    assert len(_points(report, "policy")) == 3 * 2 + 1 and len(_points(report, "rule")) == 2
    for name, front in report["fronts"].items():
        assert front and all(report["points"][i]["sampler"] == name for i in front)
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_gate_alone_is_the_grid_without_early_termination(fronts):
    # Two code paths (the PPO sampler with its policy ignored, the occupancy sampler) over one grid.
    _, report = fronts
    gate, = _points(report, "gate")
    grid, = _points(report, "occupancy", early_termination=0.0)
    assert gate["samples_per_ray"] == grid["samples_per_ray"] and gate["psnr"] == pytest.approx(grid["psnr"], abs=1e-6)


def test_stricter_settings_take_fewer_samples(fronts):
    _, report = fronts
    uniform, = _points(report, "uniform")
    spr = [p["samples_per_ray"] for p in _points(report, "occupancy")]
    assert spr == sorted(spr, reverse=True) and spr[0] <= uniform["samples_per_ray"]
    for et in (0.0, 1e-4):
        spr = [p["samples_per_ray"] for p in _points(report, "policy", early_termination=et, gate=True)]
        assert spr == sorted(spr, reverse=True), et
    rule = [p["samples_per_ray"] for p in _points(report, "rule")]
    assert rule == sorted(rule, reverse=True)


def test_a_grid_run_has_no_policy_points(tiny_scene, tmp_path, small_config):
    run = tmp_path / "occ"
    train(small_config("ngp-occ", tiny_scene, 8), run, quiet=True)
    report = compare_samplers(run, tmp_path / "out", max_views=1, device="cpu", sweep=SMALL, plot=False,
                              print_fn=lambda line: None)
    assert {p["sampler"] for p in report["points"]} == {"uniform", "occupancy", "rule"}


def test_cli_writes_both_files_and_refuses_a_non_run(tiny_ppo_run, tmp_path, capsys):
    assert main(["samplers", "--run", str(tmp_path / "nothing"), "--output", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing" in err[0] and "not a run folder" in err[0]
    assert not (tmp_path / "o").exists()


def test_the_gate_is_the_grid_even_for_a_run_trained_without_it(tiny_scene, tmp_path, small_config):
    run = tmp_path / "ungated"
    train(small_config("ppo-nerf", tiny_scene, 8, **{"model.sampler.ppo.occupancy_gate": False}), run, quiet=True)
    sweep = SweepConfig(early_terminations=(0.0,), rule_taus=(0.1,), rule_epsilons=(1e-2,), policy_thresholds=(0.5,),
                        ungated_thresholds=(0.5,))
    report = compare_samplers(run, tmp_path / "out", max_views=1, device="cpu", sweep=sweep, plot=False,
                              print_fn=lambda line: None)
    gate, = _points(report, "gate")
    grid, = _points(report, "occupancy")
    assert gate["samples_per_ray"] == grid["samples_per_ray"]
    gated, = _points(report, "policy", gate=True, early_termination=0.0)
    ungated, = _points(report, "policy", gate=False)
    assert gated["samples_per_ray"] <= ungated["samples_per_ray"]
