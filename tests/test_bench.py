"""`ppo-nerf bench`: presets trained and evaluated in child processes, results.json / results.md /
figures; the schema and the figures on a synthetic results dict; failures recorded, not fatal."""

import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from ppo_nerf.bench.figures import make_figures
from ppo_nerf.bench.records import time_to_psnr
from ppo_nerf.bench.report import results_markdown
from ppo_nerf.bench.run import bench, finish, parse_presets
from ppo_nerf.bench.schema import PAPER, TOP_LEVEL_FIELDS, check_results, empty_record, fmt_duration, time_unit
from ppo_nerf.cli import main
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.heat_maps import ERROR_VMAX, SAMPLES_VMAX, decode_heat_map, heat_map

FIGURES = ("fig4_training_time.png", "fig5_rendering_time.png", "fig6_memory.png", "fig7_visual_comparison.png",
           "psnr_vs_time.png", "samples_per_pixel.png")
PRESETS = "ngp-uniform,ngp-occ,ppo-nerf"


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from ppo_nerf.data.scene_generator import make_scene

    return make_scene(tmp_path_factory.mktemp("bench-scene"), n_train=12, n_val=2, n_test=2, resolution=16, seed=0)


@pytest.fixture(scope="module")
def benched(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "out"
    lines = []
    results = bench(scene, PRESETS, out, max_steps=3, eval_views=2, device="cpu", poll_seconds=0.5,
                      command=["ppo-nerf", "bench", "--test"], print_fn=lines.append)
    return out, results, lines


def check_png(path: Path, min_side: int = 200) -> np.ndarray:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = iio.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= min_side, img.shape
    assert img[..., :3].std() > 5, f"{path.name} looks blank"
    return img


def test_results_json_follows_the_schema(benched):
    out, results, _ = benched
    assert check_results(results) == []
    on_disk = json.loads((out / "results.json").read_text())
    assert check_results(on_disk) == []
    assert on_disk == json.loads(json.dumps(results))
    assert [r["preset"] for r in on_disk["presets"]] == PRESETS.split(",")


def test_results_record_the_machine_budget_and_command(benched):
    _, results, _ = benched
    for key in ("platform", "python", "torch_threads"):
        assert key in results["machine"]
    assert results["device"]["resolved"] == "cpu" and results["torch"]
    assert results["command"] == "ppo-nerf bench --test"
    assert results["budget"] == {"max_time": None, "max_steps": 3, "kind": "steps"}
    assert results["eval_views"] == 2 and results["reference_preset"] == "ngp-uniform"
    assert results["git_commit"] is None or len(results["git_commit"]["commit"]) == 40


def test_every_preset_trained_with_its_peak_memory_and_curve(benched):
    for r in benched[1]["presets"]:
        assert r["error"] is None and r["status"] == "ok", r["error"]
        assert r["steps"] == 3 and r["train_seconds"] > 0 and r["train_wall_seconds"] >= r["train_seconds"]
        assert r["rays_per_second"] > 0
        assert r["train_peak_memory_kind"] == "cpu_rss" and 50 < r["train_peak_memory_mb"] < 20000
        assert set(r["time_to_psnr"]) == {"20", "25", "28", "30"}
        assert r["val_curve"] and all({"time", "val_psnr"} <= set(p) for p in r["val_curve"])
        assert (Path(r["run_dir"]) / "train.log").is_file()


def test_every_preset_evaluated_with_its_images(benched):
    for r in benched[1]["presets"]:
        assert r["test_psnr"] is not None and 0 < r["test_ssim"] <= 1
        assert r["test_lpips"] is not None or r["lpips_unavailable_reason"]
        assert r["samples_per_ray"] > 0 and r["render_seconds_per_image"] > 0 and r["eval_peak_memory_mb"] > 0
        assert r["eval_views"] == 2 and len(r["per_image"]) == 2
        assert r["eval_peak_memory_kind"] == "cpu_rss"
        for p in r["per_image"]:
            for suffix in ("", "_error", "_samples"):
                assert (Path(r["images_dir"]) / f"{p['name']}{suffix}.png").is_file()


def test_uniform_sampling_takes_every_interval(benched):
    # the occupancy grid is not refreshed before step 16, so it can only keep as many
    by = {r["preset"]: r for r in benched[1]["presets"]}
    assert by["ngp-uniform"]["samples_per_ray"] == 192.0 >= by["ngp-occ"]["samples_per_ray"]


def test_results_md_has_the_papers_tables_and_rows(benched):
    md = (benched[0] / "results.md").read_text()
    assert "## Table 2" in md and "## Table 3" in md
    for text in ("18.2 h", "11.4", "45,266", "4.8 h", "6.3", "31,714", "-73.6%", "-44.7%", "-29.9%", "30.58", "32.37",
                 "0.9556", "0.9654", "0.0750", "0.0668", "ngp-occ", "ppo-nerf"):
        assert text in md, text


def test_figures_are_drawn(benched):
    out, results, _ = benched
    assert sorted(Path(f).name for f in results["figures"]) == sorted(FIGURES)
    assert results["figures_skipped"] is None
    for name in FIGURES:
        check_png(out / "figures" / name)


def test_progress_lines_and_the_summary_table(benched):
    lines = benched[2]
    text = "\n".join(lines)
    assert "[1/3] ngp-uniform: training" in text and "[3/3] ppo-nerf: test PSNR" in text
    assert "elapsed" in text  # the progress lines polled from train_log.jsonl
    assert any(l.startswith("preset ") and "ngp-occ" in l for l in lines)  # the summary table at the end


def test_unknown_preset_fails_before_anything(scene, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["bench", "--data", str(scene), "--presets", "ngp-occ,bogus", "--max-steps", "1", "--output", str(out)])
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip()]
    assert code != 0 and len(lines) == 1 and "bogus" in lines[0] and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(PPONeRFError, match="more than once"):
        parse_presets("ngp-occ,ngp-occ")
    with pytest.raises(PPONeRFError, match="no preset"):
        parse_presets(" , ")
    assert parse_presets("nerf, ppo-nerf") == ["nerf", "ppo-nerf"]


def test_missing_data_is_one_line(tmp_path, capsys):
    code = main(["bench", "--data", str(tmp_path / "nope"), "--presets", "ngp-occ", "--output", str(tmp_path / "o")])
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code != 0 and len(lines) == 1 and "nope" in lines[0]


def test_failed_child_is_recorded_and_exit_nonzero(scene, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(scene, broken)
    (broken / "transforms_val.json").unlink()  # the trainer needs the val split: the child fails
    out = tmp_path / "out"
    code = main(["bench", "--data", str(broken), "--presets", "ngp-uniform", "--max-steps", "1", "--device", "cpu",
                 "--no-figures", "--output", str(out)])
    captured = capsys.readouterr()
    assert code == 1 and "ngp-uniform" in captured.err
    results = json.loads((out / "results.json").read_text())
    assert check_results(results) == []
    rec = results["presets"][0]
    assert rec["status"] == "failed" and rec["failed_stage"] == "train"
    assert "transforms_val.json" in rec["error"]
    assert "Failures" in (out / "results.md").read_text()


# ------------------------------------------------------------------ synthetic results, no training


def synthetic_results(scene: Path, tmp_path: Path) -> dict:
    from ppo_nerf.data.images import write_png

    rng = np.random.default_rng(0)
    res = {k: None for k in TOP_LEVEL_FIELDS}
    res.update(schema_version=1, command="ppo-nerf bench --synthetic", argv=["ppo-nerf"],
               machine={"platform": "test", "cpu_count": 2, "torch_threads": 2, "processor": "x"},
               device={"requested": "cpu", "resolved": "cpu"}, torch="2.x", git_commit=None, data=str(scene),
               downscale=1, budget={"max_time": 60.0, "max_steps": None, "kind": "time"}, eval_views=2,
               reference_preset="nerf", paper=PAPER, figures=[], figures_skipped=None)
    recs = []
    for i, (name, spr) in enumerate((("nerf", 192.0), ("ngp-occ", 20.0), ("ppo-nerf", 12.0))):
        rec = empty_record(name)
        images = tmp_path / name / "test_images"
        images.mkdir(parents=True)
        per = []
        for view in ("r_0", "r_1"):
            write_png(images / f"{view}.png", rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
            write_png(images / f"{view}_error.png", heat_map(rng.random((16, 16)) * ERROR_VMAX, vmax=ERROR_VMAX))
            write_png(images / f"{view}_samples.png",
                      heat_map(np.full((16, 16), min(spr, SAMPLES_VMAX)) * np.linspace(0, 1, 16), vmax=SAMPLES_VMAX))
            per.append({"name": view, "psnr": 25.0 + i, "ssim": 0.9, "samples_per_ray": spr, "render_seconds": 1.0})
        curve = [{"time": t, "step": 10 * t, "val_psnr": 15 + (i + 1) * 3 * np.log1p(t)} for t in (0.5, 5, 20, 60)]
        rec.update(status="ok", run_dir=str(tmp_path / name), train_log="x", steps=100 * (i + 1), train_seconds=60.0 / (i + 1),
                   train_wall_seconds=65.0, rays_per_second=1e4 * (i + 1), final_val_psnr=curve[-1]["val_psnr"],
                   train_peak_memory_mb=3000.0 / (i + 1), train_peak_memory_kind="cpu_rss", train_peak_rss_mb=3000.0,
                   val_curve=curve, time_to_psnr=time_to_psnr(curve), eval_json="x", images_dir=str(images),
                   test_psnr=25.0 + i, test_ssim=0.9, test_lpips=None, lpips_unavailable_reason="LPIPS unavailable: test",
                   samples_per_ray=spr, render_seconds_per_image=2.0 / (i + 1), eval_peak_memory_mb=900.0,
                   eval_peak_memory_kind="cpu_rss", eval_views=2, eval_views_in_split=2, eval_seconds=3.0,
                   per_image=per, background=[1.0, 1.0, 1.0])
        recs.append(rec)
    res["presets"] = recs
    return res


def test_schema_and_tables_on_synthetic_results(scene, tmp_path):
    res = synthetic_results(scene, tmp_path)
    assert check_results(res) == []
    broken = json.loads(json.dumps(res))
    del broken["git_commit"]
    del broken["presets"][1]["test_ssim"]
    broken["presets"][2]["lpips_unavailable_reason"] = None
    problems = check_results(broken)
    assert "missing git_commit" in problems and "ngp-occ: missing test_ssim" in problems
    assert any("ppo-nerf: test_lpips" in p for p in problems)

    md = results_markdown(res)
    table2 = md.split("## Table 2")[1].split("## Table 3")[0]
    # against nerf: half the training time -> -50.0%, a third -> -66.7%
    assert "| ngp-occ | 30.0 s | -50.0% |" in table2 and "| ppo-nerf | 20.0 s | -66.7% |" in table2
    assert "| nerf | 60.0 s | - |" in table2
    assert "LPIPS n/a: LPIPS unavailable: test" in md
    assert time_to_psnr([{"time": 1.0, "val_psnr": 21.0}, {"time": 2.0, "val_psnr": 29.0}]) == \
        {"20": 1.0, "25": 2.0, "28": 2.0, "30": None}


def test_heat_maps_decode_to_their_values():
    for vmax in (SAMPLES_VMAX, ERROR_VMAX):
        vals = np.linspace(0, vmax, 50).reshape(5, 10)
        assert np.abs(decode_heat_map(heat_map(vals, vmax=vmax), vmax) - vals).max() < vmax / 255


def test_durations_read_in_one_unit():
    assert [fmt_duration(s) for s in (None, 95.0, 750.0, 3 * 3600.0)] == ["-", "95.0 s", "12.5 min", "3.00 h"]
    assert time_unit(100.0) == (1.0, "seconds") and time_unit(600.0) == (60.0, "minutes")
    assert time_unit(8000.0) == (3600.0, "hours")


def test_figures_on_synthetic_results(scene, tmp_path):
    made, skipped = make_figures(synthetic_results(scene, tmp_path), tmp_path / "figures")
    assert skipped is None
    assert sorted(p.name for p in made) == sorted(FIGURES)
    for p in made:
        check_png(p)


def test_without_matplotlib_figures_are_skipped_with_one_line(scene, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    res = synthetic_results(scene, tmp_path)
    lines = []
    finish(res, tmp_path, 0.0, figures=True, print_fn=lines.append)
    skipped = [l for l in lines if l.startswith("figures skipped:")]
    assert len(skipped) == 1 and "matplotlib" in skipped[0]
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["figures"] == [] and "matplotlib" in on_disk["figures_skipped"]
    assert "## Table 3" in (tmp_path / "results.md").read_text()


def test_nproc_trains_each_preset_on_that_many_ranks(scene, tmp_path):
    out = tmp_path / "out"
    results = bench(scene, "ngp-occ", out, max_steps=4, eval_views=1, device="cpu", poll_seconds=0.5,
                    figures=False, nproc=2, print_fn=lambda line: None)
    rec = results["presets"][0]
    assert rec["status"] == "ok", rec["error"]
    assert results["nproc"] == 2 and rec["world_size"] == 2 and rec["steps"] == 4
    assert rec["train_peak_memory_mb"] > 0
    assert "in 2 data-parallel processes" in (out / "results.md").read_text()
    assert check_results(json.loads((out / "results.json").read_text())) == []
