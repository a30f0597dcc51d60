"""What each `ppo-nerf` subcommand does: thin functions over the library, one per command, each
returning its exit code (cli.py parses the arguments and turns errors into one line)."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from ppo_nerf import exit_codes
from ppo_nerf.errors import PPONeRFError


def cmd_make_scene(args) -> int:
    from ppo_nerf.data.scene_generator import make_environment_scene, make_scene

    n, res, t = args.views, args.resolution or (192 if args.environment else 64), time.perf_counter()
    if args.environment:  # one transforms.json (instant-ngp), every 8th view a test view
        out, what = make_environment_scene(args.output, n_views=n, resolution=res, seed=args.seed), "views in a room"
    else:
        out, what = make_scene(args.output, n_train=n, n_val=max(2, n // 12), n_test=max(4, n // 8), resolution=res,
                               seed=args.seed), "train views"
    print(f"wrote a procedural scene ({n} {what}, {res}x{res}) to {out} in {time.perf_counter() - t:.1f} s")
    return 0


def cmd_process_data(args) -> int:
    from ppo_nerf.capture.process import ProcessConfig, process_data

    flags = ("output", "images", "video", "frames", "max_size", "feature_size", "max_features", "first_octave",
             "guided_matching", "min_pose_inliers", "camera_per_image", "matcher", "min_registered", "overwrite",
             "seed", "verbose")
    print(process_data(ProcessConfig(**{k: getattr(args, k) for k in flags}), log=print).summary())
    return 0


@dataclasses.dataclass(frozen=True)
class ConfigFlag:
    """A ``train`` flag that sets one config field: the one table ``build_train_config`` and
    ``resume_config`` both read, so that no flag is copied onto the config by hand."""

    dest: str
    """The flag's argparse name (``--log2-hashmap-size``: ``log2_hashmap_size``)."""
    path: str
    """The config field it sets, dotted from RunConfig (``model.ngp.grid.log2_hashmap_size``)."""
    on_resume: str
    """"fixed": a resumed run keeps its own, and another value is an error (it would be another run);
    "set": speed, memory or checkpoints only, so a resumed run takes the new value."""

    @property
    def flag(self) -> str:
        return "--" + self.dest.replace("_", "-")


CONFIG_FLAGS = (
    ConfigFlag("downscale", "downscale", "fixed"),
    ConfigFlag("seed", "seed", "fixed"),
    ConfigFlag("log2_hashmap_size", "model.ngp.grid.log2_hashmap_size", "fixed"),
    ConfigFlag("samples_per_step", "train.target_samples_per_step", "fixed"),
    ConfigFlag("appearance_dim", "model.ngp.appearance_dim", "fixed"),
    ConfigFlag("depth_loss", "train.depth_loss", "fixed"),
    ConfigFlag("distortion_loss", "train.distortion_loss", "fixed"),
    ConfigFlag("chroma_loss", "train.chroma_loss", "fixed"),
    ConfigFlag("lr_final_factor", "train.lr_final_factor", "fixed"),
    ConfigFlag("coarse_to_fine", "model.ngp.coarse_to_fine", "fixed"),
    ConfigFlag("color_basis", "model.ngp.color_basis", "fixed"),
    ConfigFlag("cull_unseen", "model.sampler.occupancy.cull_unseen", "fixed"),  # whichever grid the preset has
    ConfigFlag("cull_unseen", "model.sampler.ppo.occupancy.cull_unseen", "fixed"),
    ConfigFlag("keep_every", "train.keep_every", "set"),
    ConfigFlag("checkpoint_seconds", "train.checkpoint_seconds", "set"),
    ConfigFlag("render_chunk", "train.render_chunk", "set"),
    ConfigFlag("mlp_backend", "model.ngp.mlp_backend", "set"),  # the same maths: a resume may change it
)
"""Every ``train`` flag that is a config field. The budget (``--max-steps``, ``--max-time``) and
``--precision`` (whose "auto" resolves per machine) are set by their own code below."""


def _given(args, f: ConfigFlag):
    """The flag's value; None where it is not given, or is "auto" for a fixed size (the preset's own
    on a new run, the run's own on resume)."""
    value = getattr(args, f.dest, None)
    return None if value is None or (value == "auto" and f.on_resume == "fixed") else value


def _get(cfg, path: str):
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _set(cfg, path: str, value) -> None:
    *parents, name = path.split(".")
    for part in parents:
        cfg = getattr(cfg, part)
    setattr(cfg, name, value)


def _set_budget(cfg, args) -> None:
    if args.max_steps is not None:
        cfg.train.max_steps = args.max_steps
        cfg.train.max_time = args.max_time
    elif args.max_time is not None:
        cfg.train.budget_by_time(args.max_time)


def build_train_config(args):
    from ppo_nerf.configs import preset

    if args.data is None:
        raise PPONeRFError("train needs --data (or --resume RUN to continue a run)")
    if args.preset is None:
        args.preset, why = default_preset(Path(args.data))
        print(f"training {args.preset} ({why}; --preset chooses another)", file=sys.stderr)
    elif args.preset in FOR_CAPTURES and default_preset(Path(args.data))[0] == "ngp-capture":
        print(f"note: {args.data} is an unbounded capture; --preset {FOR_CAPTURES[args.preset]} is {args.preset} with "
              f"what captures need (docs/captures.md)", file=sys.stderr)
    cfg = preset(args.preset)
    cfg.data = str(args.data)
    cfg.device = args.device
    _check_hash_grid_flags(cfg, args)
    for f in CONFIG_FLAGS:
        if _given(args, f) is not None:
            _set(cfg, f.path, _given(args, f))
    _set_budget(cfg, args)
    cfg.model.ngp.precision = getattr(args, "precision", None) or "auto"
    return cfg


FOR_CAPTURES = {"ngp-occ": "ngp-capture", "ppo-nerf": "ppo-capture"}
"""Presets and their variants for real captures (the depth loss, the levels opened coarse to fine)."""


def default_preset(data: Path) -> tuple[str, str]:
    """The preset for a dataset when none is given, and why: ngp-capture where the scene is unbounded
    (an instant-ngp ``aabb_scale`` above 1, as process-data writes), ngp-occ for a bounded one."""
    from ppo_nerf.data.blender import read_json

    ngp = data / "transforms.json"
    if ngp.is_file() and not (data / "transforms_train.json").is_file():
        meta = read_json(ngp)
        scale = meta.get("aabb_scale", 1) if isinstance(meta, dict) else 1
        if isinstance(scale, (int, float)) and scale > 1:
            return "ngp-capture", f"{ngp} has aabb_scale {scale:g}: an unbounded capture"
    return "ngp-occ", "a bounded scene"


HASH_GRID_FLAGS = {"appearance_dim": "appearance embedding", "coarse_to_fine": "hash-grid levels to open in turn",
                   "color_basis": "colour basis"}
"""``train`` flags that only the hash-grid field (fields/ngp.py) reads, and what another field lacks."""


def _check_hash_grid_flags(cfg, args) -> None:
    """A hash-grid flag given (non-zero) to a preset of another field would do nothing: say so."""
    for dest, what in HASH_GRID_FLAGS.items():
        if getattr(args, dest, None) and cfg.model.field_type != "ngp":
            flag = "--" + dest.replace("_", "-")
            raise PPONeRFError(f"{flag}: the {cfg.method!r} preset's field has no {what}")


def resume_config(args):
    """The run's own config with the new budget; a flag that would make it another run is an error."""
    from ppo_nerf.pipeline import load_config

    run = Path(args.resume)
    cfg = load_config(run)
    if args.output is not None and Path(args.output).resolve() != run.resolve():
        raise PPONeRFError(f"--resume {run} trains into that run folder; drop --output {args.output}")
    if args.preset is not None and args.preset != cfg.method:
        raise PPONeRFError(f"--resume {run}: the run is {cfg.method!r}, not --preset {args.preset!r}")
    if args.data is not None and Path(args.data).resolve() != Path(cfg.data).resolve():
        raise PPONeRFError(f"--resume {run}: the run trains on {cfg.data}, not --data {args.data}")
    for f in CONFIG_FLAGS:
        given, have = _given(args, f), _get(cfg, f.path)
        if given is None:
            continue
        if f.on_resume == "set":
            _set(cfg, f.path, given)
        elif given != have:
            raise PPONeRFError(f"--resume {run}: the run has {f.flag} {have}; it cannot change on resume")
    if args.overwrite:
        raise PPONeRFError("--resume continues a run; --overwrite would start it anew: give one of them")
    if cfg.model.ngp.precision == "auto":  # a config saved before the setting existed: that run trained fp32
        cfg.model.ngp.precision = "fp32"
    given = getattr(args, "precision", None)
    if given not in (None, "auto", cfg.model.ngp.precision) and cfg.model.field_type == "ngp":
        # one run, one precision: a run's PSNR must be what that precision bought (auto keeps the run's own)
        raise PPONeRFError(f"--resume {run}: the run trains in precision {cfg.model.ngp.precision}; "
                           f"--precision {given} cannot change on resume (start a new run)")
    cfg.device = args.device
    _set_budget(cfg, args)
    return cfg


def cmd_train(args) -> int:
    from ppo_nerf.engine.trainer import train

    if args.resume is not None:
        cfg, out, resume = resume_config(args), Path(args.resume), True
    else:
        if args.output is None:
            raise PPONeRFError("train needs --output RUN (or --resume RUN to continue a run)")
        cfg, out, resume = build_train_config(args), Path(args.output), False
        if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()) and not args.overwrite:
            raise PPONeRFError(f"{out}: already holds a trained run (continue it with --resume {out}, pass "
                               f"--overwrite to train over it, or pick another --output)")
    preview = None
    if args.view:
        if cfg.model.field_type != "ngp":
            raise PPONeRFError(f"--view: the web viewer shows hash-grid presets, not {args.preset!r}")
        from ppo_nerf.web.live import LivePreview

        preview = LivePreview(out, cfg, host=args.host, port=args.port, every=args.view_every,
                              open_browser=not args.no_browser)
    try:
        summary = train(cfg, out, on_step=preview, resume=resume, overwrite=bool(args.overwrite))
    finally:
        if preview is not None:
            preview.close()
    return exit_codes.BY_SIGNAL.get(summary["stopped_by"], exit_codes.DONE)


def cmd_export(args) -> int:
    from ppo_nerf.pipeline import resolve_device
    from ppo_nerf.web.export import DEFAULT_EARLY_TERMINATION, export_run, format_summary

    device = resolve_device(getattr(args, "device", "auto"))
    if args.format == "baked":
        from ppo_nerf.web.bake import BakeConfig
        from ppo_nerf.web.baked_bundle import export_baked_run

        cfg = BakeConfig()
        if args.early_termination is not None:
            cfg = dataclasses.replace(cfg, early_termination=args.early_termination)
        if args.bake_resolution is not None:
            cfg = dataclasses.replace(cfg, resolution=args.bake_resolution)
        if args.bake_colour is not None:
            cfg = dataclasses.replace(cfg, colour=args.bake_colour)
        if args.bake_min_code is not None:
            cfg = dataclasses.replace(cfg, min_code=args.bake_min_code)
        print(format_summary(export_baked_run(Path(args.run), Path(args.output), cfg, args.include_source,
                                              device=device)))
        return 0
    et = DEFAULT_EARLY_TERMINATION if args.early_termination is None else args.early_termination
    print(format_summary(export_run(Path(args.run), Path(args.output), early_termination=et,
                                    precision=args.precision, include_source=args.include_source)))
    return 0


def cmd_view(args) -> int:
    from ppo_nerf.web.bundle import check_bundle
    from ppo_nerf.web.live import bundle_for_run, serve_until_interrupted

    bundle = Path(args.bundle) if args.bundle else bundle_for_run(Path(args.run), kind=args.format)
    check_bundle(bundle)
    serve_until_interrupted(bundle, host=args.host, port=args.port, open_browser=not args.no_browser)
    return 0


def cmd_eval(args) -> int:
    from ppo_nerf.eval.evaluate import evaluate

    evaluate(Path(args.run), Path(args.output), data=args.data, split=args.split, device=args.device,
             max_views=args.max_views, save_images=not args.no_images, lpips_net=args.lpips_net,
             render_chunk=args.render_chunk or "auto")
    return 0


def cmd_samplers(args) -> int:
    from ppo_nerf.eval.fronts import compare_samplers

    if not (Path(args.run) / "config.json").is_file():
        raise PPONeRFError(f"{args.run}: not a run folder (no config.json)")
    argv = sys.argv[1:] if args.argv is None else args.argv
    compare_samplers(Path(args.run), Path(args.output), data=args.data, split=args.split, max_views=args.max_views,
                     device=args.device, render_chunk=args.render_chunk or "auto",
                     command=" ".join(["ppo-nerf"] + list(argv)))
    print(f"wrote {Path(args.output) / 'samplers.json'} and {Path(args.output) / 'pareto.png'}")
    return 0


def cmd_render(args) -> int:
    from ppo_nerf.eval.render import render

    render(Path(args.run), Path(args.output), device=args.device, c2w=args.c2w, width=args.width,
           height=args.height, fov_x=args.fovx, n_frames=args.frames, fps=args.fps,
           render_chunk=args.render_chunk or "auto")
    return 0


def cmd_bench(args) -> int:
    from ppo_nerf.bench.run import bench

    results = bench(args.data, args.presets, args.output, downscale=args.downscale, max_time=args.max_time,
                    max_steps=args.max_steps, eval_views=args.eval_views, device=args.device, seed=args.seed,
                    command=["ppo-nerf"] + list(sys.argv[1:] if args.argv is None else args.argv),
                    figures=not args.no_figures, nproc=args.nproc)
    failed = [r["preset"] for r in results["presets"] if r.get("error")]
    if failed:
        print(f"ppo-nerf bench: {len(failed)} of {len(results['presets'])} presets failed: {', '.join(failed)} "
              f"(see {Path(args.output) / 'results.json'})", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args) -> int:
    from ppo_nerf.configs import preset
    from ppo_nerf.data.scene_generator import make_scene
    from ppo_nerf.engine.trainer import train
    from ppo_nerf.eval.evaluate import evaluate
    from ppo_nerf.eval.render import render

    root = Path(args.output)
    scene = root / "scene"
    run = root / f"run-{args.preset}"
    print(f"[1/5] making a procedural scene in {scene}")
    make_scene(scene, n_train=60, n_val=4, n_test=8, resolution=args.resolution, seed=0)
    print(f"[2/5] training {args.preset} for {args.max_time:.0f} s on {args.device} -> {run}")
    cfg = preset(args.preset)
    cfg.data, cfg.device = str(scene), args.device
    cfg.train.budget_by_time(args.max_time)
    train(cfg, run)
    print("[3/5] evaluating on the test views")
    report = evaluate(run, run / "eval" / "test.json", device=args.device)
    print("[4/5] rendering an orbit video")
    video = render(run, run / "orbit.mp4", device=args.device, n_frames=48)
    bundle = None
    if cfg.model.field_type == "ngp":
        print("[5/5] exporting the web bundle")
        from ppo_nerf.web.export import export_run, format_summary

        bundle = run / "bundle"
        print(format_summary(export_run(run, bundle)))
    else:
        print(f"[5/5] no web bundle: {args.preset} is not a hash-grid preset")
    r = report["results"]
    print("\ndone:")
    print(f"  scene        {scene}")
    print(f"  run          {run}   (TensorBoard: tensorboard --logdir {run})")
    print(f"  metrics      {run / 'eval' / 'test.json'}   PSNR {r['psnr']:.2f} dB, "
          f"{r['samples_per_ray']:.1f} samples/ray, {r['render_seconds_per_image']:.3f} s/image")
    print(f"  test renders {run / 'eval' / 'test_images'}")
    print(f"  video        {video}")
    if bundle is not None:
        print(f"  web bundle   {bundle}   (ppo-nerf view --bundle {bundle})")
    if bundle is not None and not args.no_view:
        from ppo_nerf.web.live import serve_until_interrupted

        serve_until_interrupted(bundle, host=args.host, port=args.port, open_browser=not args.no_browser,
                                fallback=True)
    return 0
