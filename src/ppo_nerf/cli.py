"""`ppo-nerf` command line: thin entry points over the library.

Exit codes: 0 done; 1 failure (a run that could not go on, or a bug: one line, `--debug` for the
traceback); 2 user error (a bad dataset, flag, run folder or checkpoint: a PPONeRFError, one line
that names the file and the problem); 130 / 143 interrupted by SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Optional, Sequence

from ppo_nerf.errors import PPONeRFError, TrainingError

EXIT_DONE, EXIT_FAILURE, EXIT_USER_ERROR, EXIT_SIGINT, EXIT_SIGTERM = 0, 1, 2, 130, 143


def _positive_int(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def _positive_float(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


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

    flags = ("output", "images", "video", "frames", "max_size", "matcher", "min_registered", "overwrite", "seed",
             "verbose")
    print(process_data(ProcessConfig(**{k: getattr(args, k) for k in flags}), log=print).summary())
    return 0


def _set_budget(cfg, args) -> None:
    if args.max_steps is not None:
        cfg.train.max_steps = args.max_steps
        cfg.train.max_time = args.max_time
    elif args.max_time is not None:
        cfg.train.max_steps = 10 ** 9  # the time budget decides
        cfg.train.max_time = args.max_time
    if args.keep_every is not None:
        cfg.train.keep_every = args.keep_every


def build_train_config(args):
    from ppo_nerf.configs import preset

    if args.data is None or args.preset is None:
        raise PPONeRFError("train needs --data and --preset (or --resume RUN to continue a run)")
    cfg = preset(args.preset)
    cfg.data = str(args.data)
    cfg.downscale = args.downscale if args.downscale is not None else 1
    cfg.seed = args.seed if args.seed is not None else 0
    cfg.device = args.device
    _set_budget(cfg, args)
    if args.log2_hashmap_size is not None:
        cfg.model.ngp.grid.log2_hashmap_size = args.log2_hashmap_size
    return cfg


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
    for flag, given, have in (("--downscale", args.downscale, cfg.downscale), ("--seed", args.seed, cfg.seed),
                              ("--log2-hashmap-size", args.log2_hashmap_size, cfg.model.ngp.grid.log2_hashmap_size)):
        if given is not None and given != have:
            raise PPONeRFError(f"--resume {run}: the run has {flag} {have}; it cannot change on resume")
    if args.overwrite:
        raise PPONeRFError("--resume continues a run; --overwrite would start it anew: give one of them")
    cfg.device = args.device
    _set_budget(cfg, args)
    return cfg


def cmd_train(args) -> int:
    from ppo_nerf.engine.trainer import EXIT_CODES, train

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
        summary = train(cfg, out, on_step=preview, resume=resume)
    finally:
        if preview is not None:
            preview.close()
    return EXIT_CODES.get(summary["stopped_by"], EXIT_DONE)


def cmd_export(args) -> int:
    from ppo_nerf.web.export import export_run, format_summary

    print(format_summary(export_run(Path(args.run), Path(args.output), early_termination=args.early_termination,
                                    precision=args.precision, include_source=args.include_source)))
    return 0


def cmd_view(args) -> int:
    from ppo_nerf.web.bundle import check_bundle
    from ppo_nerf.web.live import bundle_for_run, serve_until_interrupted

    bundle = Path(args.bundle) if args.bundle else bundle_for_run(Path(args.run))
    check_bundle(bundle)
    serve_until_interrupted(bundle, host=args.host, port=args.port, open_browser=not args.no_browser)
    return 0


def cmd_eval(args) -> int:
    from ppo_nerf.eval.evaluate import evaluate

    evaluate(Path(args.run), Path(args.output), data=args.data, split=args.split, device=args.device,
             max_views=args.max_views, save_images=not args.no_images, lpips_net=args.lpips_net)
    return 0


def cmd_samplers(args) -> int:
    from ppo_nerf.eval.fronts import compare_samplers

    if not (Path(args.run) / "config.json").is_file():
        raise PPONeRFError(f"{args.run}: not a run folder (no config.json)")
    compare_samplers(Path(args.run), Path(args.output), data=args.data, split=args.split, max_views=args.max_views,
                     device=args.device, command=" ".join(["ppo-nerf"] + list(sys.argv[1:] if args.argv is None
                                                                             else args.argv)))
    print(f"wrote {Path(args.output) / 'samplers.json'} and {Path(args.output) / 'pareto.png'}")
    return 0


def cmd_render(args) -> int:
    from ppo_nerf.eval.render import render

    render(Path(args.run), Path(args.output), device=args.device, c2w=args.c2w, width=args.width,
           height=args.height, fov_x=args.fovx, n_frames=args.frames, fps=args.fps)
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
    cfg.train.max_steps, cfg.train.max_time = 10 ** 9, args.max_time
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


def _add_server_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--host", default="127.0.0.1", help="address the viewer server binds (default: loopback only)")
    s.add_argument("--port", type=int, default=7007, help="port of the viewer server")
    s.add_argument("--no-browser", action="store_true", help="print the viewer URL without opening a browser")


def make_parser() -> argparse.ArgumentParser:
    from ppo_nerf.configs import PRESETS

    p = argparse.ArgumentParser(prog="ppo-nerf", description="Fast neural view synthesis with a PPO-trained sampler.",
                                epilog="exit codes: 0 done, 1 failure, 2 user error, 130/143 interrupted "
                                       "(SIGINT/SIGTERM)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error (also PPO_NERF_DEBUG=1)")
    sub = p.add_subparsers(dest="command", required=True)
    device_help = "auto (CUDA where available), cpu or cuda"

    s = sub.add_parser("make-scene", help="render the built-in procedural scene (Blender format)")
    s.add_argument("--output", required=True, help="folder to write")
    s.add_argument("--resolution", type=_positive_int, default=None, help="image width = height (64; 192 in a room)")
    s.add_argument("--views", type=_positive_int, default=60, help="training views (val and test get fewer)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--environment", action="store_true", help="inside a textured room, every pixel opaque "
                   "(instant-ngp format, aabb_scale 4, every 8th of --views a test view): a stand-in for a capture")
    s.set_defaults(func=cmd_make_scene)

    s = sub.add_parser("process-data", help="photos or a video -> poses (COLMAP) -> a dataset (docs/captures.md)")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, help="folder of photos of one camera")
    src.add_argument("--video", type=Path, help="video file")
    s.add_argument("--frames", type=_positive_int, help="--video: the sharpest frame of each of N windows (50)")
    s.add_argument("--max-size", type=_positive_int, metavar="PX", help="long side at most PX (mixed sizes: to one)")
    s.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                   help="match every pair (photos) or neighbours in name order (a video)")
    s.add_argument("--min-registered", type=float, default=0.5, metavar="SHARE", help="least share posed (0.5)")
    s.add_argument("--seed", type=int, default=0, help="COLMAP's random seed")
    s.add_argument("--overwrite", action="store_true", help="replace an --output folder that holds something")
    s.add_argument("--verbose", action="store_true", help="show COLMAP's log")
    s.add_argument("--output", type=Path, required=True, help="dataset folder to write (transforms.json, images/)")
    s.set_defaults(func=cmd_process_data)

    s = sub.add_parser("train", help="train a preset on a dataset, or continue a run (--resume)")
    s.add_argument("--data", default=None, help="dataset folder (Blender or instant-ngp transforms)")
    s.add_argument("--preset", default=None, choices=sorted(PRESETS), help="method")
    s.add_argument("--resume", default=None, metavar="RUN",
                   help="continue RUN from its last good checkpoint (with --max-steps/--max-time: the run's new total)")
    s.add_argument("--downscale", type=_positive_int, default=None, help="integer image downscale (default 1)")
    s.add_argument("--max-steps", type=_positive_int, default=None, help="stop after this many steps (in all)")
    s.add_argument("--max-time", type=_positive_float, default=None,
                   help="stop after this many seconds of training (in all), then save")
    s.add_argument("--keep-every", type=_positive_int, default=None, metavar="N",
                   help="keep the checkpoints of every N-th step besides the last two")
    s.add_argument("--device", default="auto", help=device_help)
    s.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    s.add_argument("--log2-hashmap-size", type=int, choices=range(12, 25), default=None, metavar="12..24",
                   help="log2 of the hash table size T per level (default 19; smaller = smaller web bundle)")
    s.add_argument("--overwrite", action="store_true", help="train into an --output that already holds a run")
    s.add_argument("--view", action="store_true", help="serve a live web preview that refreshes while training")
    s.add_argument("--view-every", type=_positive_float, default=15.0, help="seconds between live re-exports")
    _add_server_args(s)
    s.add_argument("--output", default=None, help="run folder")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("eval", help="evaluate a run on a split")
    s.add_argument("--run", required=True, help="run folder")
    s.add_argument("--data", default=None, help="dataset folder (default: the one trained on)")
    s.add_argument("--split", default="test")
    s.add_argument("--max-views", type=_positive_int, default=None, help="evaluate only the first K views")
    s.add_argument("--lpips-net", default="alex", choices=["alex", "vgg", "squeeze"])
    s.add_argument("--no-images", action="store_true", help="do not save renders and error maps")
    s.add_argument("--device", default="auto", help=device_help)
    s.add_argument("--output", required=True, help="metrics JSON to write")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("samplers", help="one trained field rendered with every sampler: samplers.json and Pareto "
                       "fronts (PSNR against samples per ray)")
    s.add_argument("--run", required=True, help="a hash-grid run folder (ngp-occ, ppo-nerf, ...)")
    s.add_argument("--data", default=None, help="dataset folder (default: the one trained on)")
    s.add_argument("--split", default="test")
    s.add_argument("--max-views", type=_positive_int, default=None, help="render only the first K views")
    s.add_argument("--device", default="auto", help=device_help)
    s.add_argument("--output", required=True, help="folder for samplers.json and pareto.png")
    s.set_defaults(func=cmd_samplers)

    s = sub.add_parser("render", help="render an orbit video or one image")
    s.add_argument("--run", required=True, help="run folder")
    s.add_argument("--output", required=True, help="FILE.mp4 (orbit) or FILE.png (one camera)")
    s.add_argument("--c2w", default=None, help='camera-to-world, "16 numbers, row-major" (for a .png)')
    s.add_argument("--width", type=_positive_int, default=None)
    s.add_argument("--height", type=_positive_int, default=None)
    s.add_argument("--fovx", type=_positive_float, default=None, help="horizontal field of view in radians")
    s.add_argument("--frames", type=_positive_int, default=60, help="frames of the orbit video")
    s.add_argument("--fps", type=_positive_int, default=24)
    s.add_argument("--device", default="auto", help=device_help)
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("export", help="write a web bundle (manifest.json, weights.bin, viewer) for a run")
    s.add_argument("--run", required=True, help="run folder (a hash-grid preset)")
    s.add_argument("--output", required=True, help="bundle folder to write (new, empty or an older bundle)")
    s.add_argument("--early-termination", type=float, default=1e-4,
                   help="the viewer stops a ray when its transmittance falls below this (0: never)")
    s.add_argument("--precision", choices=("q8", "f16"), default="q8",
                   help="q8 (default): 8-bit hash table with per-level scales, a third of the bytes; "
                        "f16: every weight float16, exact")
    s.add_argument("--include-source", action="store_true",
                   help="write the run's local path into manifest.json (off: method, checkpoint name and step only)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("view", help="serve a web bundle (or a run, exported first) and print its URL")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--bundle", help="bundle folder made by `ppo-nerf export`")
    src.add_argument("--run", help="run folder: exported to RUN/bundle first (again when a newer checkpoint exists)")
    _add_server_args(s)
    s.set_defaults(func=cmd_view)

    s = sub.add_parser("bench", help="train and evaluate presets side by side; tables and figures")
    s.add_argument("--data", required=True, help="dataset folder (Blender or instant-ngp transforms)")
    s.add_argument("--presets", default="ngp-uniform,ngp-occ,ppo-nerf,nerf",
                   help=f"comma-separated presets ({', '.join(sorted(PRESETS))})")
    s.add_argument("--downscale", type=_positive_int, default=1, help="integer image downscale")
    budget = s.add_mutually_exclusive_group()
    budget.add_argument("--max-time", type=_positive_float, default=None, help="training seconds per preset")
    budget.add_argument("--max-steps", type=_positive_int, default=None, help="training steps per preset")
    s.add_argument("--eval-views", type=_positive_int, default=None, help="evaluate only the first K test views")
    s.add_argument("--device", default="auto", help=device_help)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-figures", action="store_true", help="write results.json and results.md only")
    s.add_argument("--nproc", type=_positive_int, default=1,
                   help="train each preset data-parallel in N processes (torchrun on this machine; default 1)")
    s.add_argument("--output", required=True, help="folder for results.json, results.md, figures/ and runs/")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("demo", help="make a scene, train, evaluate and render, end to end")
    s.add_argument("--output", default="outputs/demo", help="folder for everything the demo writes")
    s.add_argument("--preset", default="ppo-nerf", choices=sorted(PRESETS), help="method (default: ppo-nerf)")
    s.add_argument("--max-time", type=_positive_float, default=120.0, help="training seconds")
    s.add_argument("--resolution", type=_positive_int, default=64)
    s.add_argument("--device", default="auto", help=device_help)
    s.add_argument("--no-view", action="store_true", help="do not serve the viewer at the end")
    _add_server_args(s)
    s.set_defaults(func=cmd_demo)
    return p


def join_matrix_values(argv: list[str]) -> list[str]:
    """``--c2w "-0.99 0.1 ..."`` as ``--c2w=-0.99 0.1 ...``: argparse takes a value that starts with
    a minus for a flag, and most camera matrices start with one."""
    out = []
    i = 0
    while i < len(argv):
        if argv[i] == "--c2w" and i + 1 < len(argv):
            out.append(f"--c2w={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = make_parser()
    raw = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(join_matrix_values(raw))
    args.argv = None if argv is None else list(argv)
    debug = args.debug or os.environ.get("PPO_NERF_DEBUG") == "1"
    try:
        return args.func(args)
    except PPONeRFError as e:
        if debug:
            traceback.print_exc()
        print(f"ppo-nerf {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"ppo-nerf {args.command}: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    except TrainingError as e:
        if debug:
            traceback.print_exc()
        print(f"ppo-nerf {args.command}: failed: {e}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as e:  # a bug, not the user's doing: one line, the traceback on request
        if debug:
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"ppo-nerf {args.command}: internal error: {type(e).__name__}: {first[:300]} "
              f"(run with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    raise SystemExit(main())
