"""`ppo-nerf` command line: thin entry points over the library.

Every error becomes one line and an exit code (exit_codes.py: 1 failure, 2 user error, ...).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path
from typing import Optional, Sequence

from ppo_nerf import allocator

allocator.request_huge_pages()  # before anything imports torch: torch reads it once (allocator.py)

from ppo_nerf import exit_codes  # noqa: E402
from ppo_nerf.commands import (cmd_bench, cmd_demo, cmd_eval, cmd_export, cmd_make_scene, cmd_process_data,  # noqa: E402
                               cmd_render, cmd_samplers, cmd_train, cmd_view)
from ppo_nerf.errors import PPONeRFError, TrainingError  # noqa: E402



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


def _nonnegative_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return v


def _nonnegative_float(text: str) -> float:
    v = float(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text}")
    return v


def _share(text: str) -> float:
    v = float(text)
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a share of the budget in [0, 1), got {text}")
    return v


def _factor(text: str) -> float:
    v = float(text)
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"expected a factor in (0, 1], got {text}")
    return v


def _add_server_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--host", default="127.0.0.1", help="address the viewer server binds (default: loopback only)")
    s.add_argument("--port", type=int, default=7007, help="port of the viewer server")
    s.add_argument("--no-browser", action="store_true", help="print the viewer URL without opening a browser")


DEVICE_HELP = "auto (CUDA where available), cpu or cuda"
CHUNK_HELP = ("rays per render chunk: auto (default: 4096 on a CPU, 2^18 on CUDA, 2^14 for nerf there) or N "
              "(speed and memory only, never the image)")


def _add_render_chunk(s: argparse.ArgumentParser, saved: bool = False) -> None:
    from ppo_nerf.sizes import parse_size

    s.add_argument("--render-chunk", type=parse_size, default=None, metavar="auto|N",
                   help=CHUNK_HELP + ("; saved in config.json" if saved else "; default: the run's own"))


def _add_make_scene(sub) -> None:
    s = sub.add_parser("make-scene", help="render the built-in procedural scene (Blender format)")
    s.add_argument("--output", required=True, help="folder to write")
    s.add_argument("--resolution", type=_positive_int, default=None, help="image width = height (64; 192 in a room)")
    s.add_argument("--views", type=_positive_int, default=60, help="training views (val and test get fewer)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--environment", action="store_true", help="inside a textured room, every pixel opaque "
                   "(instant-ngp format, aabb_scale 4, every 8th of --views a test view): a stand-in for a capture")
    s.set_defaults(func=cmd_make_scene)


def _add_process_data(sub) -> None:
    s = sub.add_parser("process-data", help="photos or a video -> poses (COLMAP) -> a dataset (docs/captures.md)")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, help="folder of photos (any sizes and orientations)")
    src.add_argument("--video", type=Path, help="video file")
    s.add_argument("--frames", type=_positive_int, help="--video: the sharpest frame of each of N windows (50)")
    s.add_argument("--max-size", type=_positive_int, metavar="PX", help="long side of the training copies at most PX "
                   "(the poses come from the photos at --feature-size)")
    s.add_argument("--feature-size", type=_positive_int, default=3200, metavar="PX",
                   help="long side SIFT looks at, at most PX (COLMAP's default 3200)")
    s.add_argument("--max-features", type=_positive_int, default=None, metavar="N",
                   help="SIFT features kept per image (COLMAP's 8192; 2048 above 24 photos; fewer: faster)")
    s.add_argument("--first-octave", type=int, choices=(-1, 0), default=None,
                   help="SIFT's first octave: -1 doubles each photo first (COLMAP's; finds the fine features), 0 "
                        "starts at its own size, about half the time (default: -1, 0 above 24 photos)")
    s.add_argument("--guided-matching", action=argparse.BooleanOptionalAction, default=None,
                   help="a second, guided matching pass: registers more of photos far apart, 0.4 s a pair here "
                        "(default: on up to 24 photos, off above; never with the sequential matcher)")
    s.add_argument("--min-pose-inliers", type=_positive_int, default=50, metavar="N",
                   help="matches an image needs to be placed (COLMAP's 30); a photo seen through fewer is left "
                        "out rather than placed wrong")
    s.add_argument("--camera-per-image", action="store_true",
                   help="one camera (intrinsics) per photo, not one per photo size")
    s.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                   help="match every pair (photos) or neighbours in name order (a video)")
    s.add_argument("--min-registered", type=float, default=0.5, metavar="SHARE", help="least share posed (0.5)")
    s.add_argument("--seed", type=int, default=0, help="COLMAP's random seed")
    s.add_argument("--overwrite", action="store_true", help="replace an --output folder that holds something")
    s.add_argument("--verbose", action="store_true", help="show COLMAP's log")
    s.add_argument("--output", type=Path, required=True, help="dataset folder to write (transforms.json, images/)")
    s.set_defaults(func=cmd_process_data)


def _add_train(sub) -> None:
    from ppo_nerf.configs import PRESETS
    from ppo_nerf.sizes import parse_size

    s = sub.add_parser("train", help="train a preset on a dataset, or continue a run (--resume)")
    s.add_argument("--data", default=None, help="dataset folder (Blender or instant-ngp transforms)")
    s.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="method (default: ngp-occ for a bounded scene, ngp-capture for an unbounded one, such as "
                        "a process-data capture; the line before training says which)")
    s.add_argument("--resume", default=None, metavar="RUN",
                   help="continue RUN from its last good checkpoint (with --max-steps/--max-time: the run's new total)")
    s.add_argument("--downscale", type=_positive_int, default=None, help="integer image downscale (default 1)")
    s.add_argument("--max-steps", type=_positive_int, default=None, help="stop after this many steps (in all)")
    s.add_argument("--max-time", type=_positive_float, default=None,
                   help="stop after this many seconds of training (in all), then save")
    s.add_argument("--keep-every", type=_positive_int, default=None, metavar="N",
                   help="keep the checkpoints of every N-th step besides the last two")
    s.add_argument("--checkpoint-seconds", type=_nonnegative_float, default=None, metavar="S",
                   help="a checkpoint every S seconds of training besides every 2000 steps (default 60; 0: off)")
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    s.add_argument("--samples-per-step", type=parse_size, default=None, metavar="auto|N",
                   help="samples the field sees per step: auto (default: 2^16 on a CPU, 2^15 for nerf; 2^18 on "
                        "CUDA), saved in config.json as the number; a resumed run keeps its own")
    _add_render_chunk(s, saved=True)
    s.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    s.add_argument("--log2-hashmap-size", type=int, choices=range(12, 25), default=None, metavar="12..24",
                   help="log2 of the hash table size T per level (default 19; smaller = smaller web bundle)")
    s.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=None,
                   help="the field's MLPs: auto (default: bf16 on a CPU with AMX-BF16 or AVX512-BF16, else fp32; "
                        "saved resolved in config.json), fp32 or bf16; a resumed run keeps its own")
    s.add_argument("--mlp-backend", choices=("auto", "cpp", "fused", "torch"), default=None,
                   help="the field's MLP kernels: auto (default: on a CPU the tiled C++ kernel for fp32 where it "
                        "builds, else fused), cpp, fused (oneDNN per layer) or torch (nn.Sequential); the same "
                        "maths, so a resume may change it")
    s.add_argument("--appearance-dim", type=_nonnegative_int, default=None, metavar="N",
                   help="a learned N-wide appearance code per training image in the colour MLP, for photos whose "
                        "exposure or white balance differ (default 0: none); held-out views use the mean code")
    s.add_argument("--depth-loss", type=_nonnegative_float, default=None, metavar="W",
                   help="weight of the depth loss on pixels of known depth (the sparse depth maps process-data "
                        "writes from COLMAP's points; default: the preset's, 0.1 for ngp-capture, else 0)")
    s.add_argument("--distortion-loss", type=_nonnegative_float, default=None, metavar="W",
                   help="weight of mip-NeRF 360's distortion loss on every training ray, which pulls its weight "
                        "into one compact peak against floaters (default 0; ngp-prop has its own; on buddha 0.002 put "
                        "a wall before the nearest camera, docs/captures.md)")
    s.add_argument("--chroma-loss", type=_nonnegative_float, default=None, metavar="W",
                   help="weigh each pixel's hue and saturation error 1 + W times its brightness error, for a capture "
                        "that renders grey (default 0: the plain squared error; docs/captures.md: 3 kept the stand-in room in "
                        "colour and hid the Buddha from one buddha photo)")
    s.add_argument("--lr-final-factor", type=_factor, default=None, metavar="F",
                   help="the learning rate decays to F times its start over the budget (default: the preset's: 0.3 for the "
                        "two capture presets, whose colour forms late, 0.1 for nerf, else 0.03; docs/captures.md)")
    s.add_argument("--coarse-to-fine", type=_share, default=None, metavar="F",
                   help="open the hash grid's levels one by one, coarsest first, over this share of the budget "
                        "(default: the preset's, 0.5 for ngp-capture, else 0: all from the start)")
    s.add_argument("--color-basis", choices=["rgb", "opponent"], default=None,
                   help="the colour MLP's output axes: rgb, or opponent (luminance and two chroma axes, the same "
                        "colours, other Adam steps; no gain measured, docs/captures.md) (default: rgb)")
    s.add_argument("--cull-unseen", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the occupancy grid's cells that no training camera sees empty (default: off; on buddha "
                        "and the room it changed no held-out pixel, docs/captures.md)")
    s.add_argument("--overwrite", action="store_true", help="train into an --output that already holds a run")
    s.add_argument("--view", action="store_true", help="serve a live web preview that refreshes while training")
    s.add_argument("--view-every", type=_positive_float, default=15.0, help="seconds between live re-exports")
    _add_server_args(s)
    s.add_argument("--output", default=None, help="run folder")
    s.set_defaults(func=cmd_train)


def _add_eval(sub) -> None:
    s = sub.add_parser("eval", help="evaluate a run on a split")
    s.add_argument("--run", required=True, help="run folder")
    s.add_argument("--data", default=None, help="dataset folder (default: the one trained on)")
    s.add_argument("--split", default="test")
    s.add_argument("--max-views", type=_positive_int, default=None, help="evaluate only the first K views")
    s.add_argument("--lpips-net", default="alex", choices=["alex", "vgg", "squeeze"])
    s.add_argument("--no-images", action="store_true", help="do not save renders and error maps")
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    _add_render_chunk(s)
    s.add_argument("--output", required=True, help="metrics JSON to write")
    s.set_defaults(func=cmd_eval)


def _add_samplers(sub) -> None:
    s = sub.add_parser("samplers", help="one trained field rendered with every sampler: samplers.json and Pareto "
                       "fronts (PSNR against samples per ray)")
    s.add_argument("--run", required=True, help="a hash-grid run folder (ngp-occ, ppo-nerf, ...)")
    s.add_argument("--data", default=None, help="dataset folder (default: the one trained on)")
    s.add_argument("--split", default="test")
    s.add_argument("--max-views", type=_positive_int, default=None, help="render only the first K views")
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    _add_render_chunk(s)
    s.add_argument("--output", required=True, help="folder for samplers.json and pareto.png")
    s.set_defaults(func=cmd_samplers)


def _add_render(sub) -> None:
    s = sub.add_parser("render", help="render an orbit video or one image")
    s.add_argument("--run", required=True, help="run folder")
    s.add_argument("--output", required=True, help="FILE.mp4 (orbit) or FILE.png (one camera)")
    s.add_argument("--c2w", default=None, help='camera-to-world, "16 numbers, row-major" (for a .png)')
    s.add_argument("--width", type=_positive_int, default=None)
    s.add_argument("--height", type=_positive_int, default=None)
    s.add_argument("--fovx", type=_positive_float, default=None, help="horizontal field of view in radians")
    s.add_argument("--frames", type=_positive_int, default=60, help="frames of the orbit video")
    s.add_argument("--fps", type=_positive_int, default=24)
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    _add_render_chunk(s)
    s.set_defaults(func=cmd_render)


def _add_export(sub) -> None:
    s = sub.add_parser("export", help="write a web bundle (manifest.json, weights.bin, viewer) for a run")
    s.add_argument("--run", required=True, help="run folder (a hash-grid preset)")
    s.add_argument("--output", required=True, help="bundle folder to write (new, empty or an older bundle)")
    s.add_argument("--early-termination", type=float, default=None,
                   help="the viewer stops a ray when its transmittance falls below this (0: never; default 1e-4, "
                        "baked 1e-2: docs/web.md)")
    s.add_argument("--precision", choices=("q8", "f16"), default="q8",
                   help="q8 (default): 8-bit hash table with per-level scales, a third of the bytes; "
                        "f16: every weight float16, exact")
    s.add_argument("--include-source", action="store_true",
                   help="write the run's local path into manifest.json (off: method, checkpoint name and step only)")
    s.add_argument("--format", choices=("neural", "baked"), default="neural",
                   help="neural (default): the hash-grid field and the PPO policy in the shader; baked: the field "
                        "sampled once into a voxel grid, one texel fetch per sample (docs/web.md)")
    s.add_argument("--bake-resolution", type=_positive_int, default=None,
                   help="a baked voxel's size: voxels along the scene box's side (256); the grid keeps only the "
                        "occupied part of that lattice")
    s.add_argument("--bake-colour", choices=("sh1-grey", "diffuse"), default=None,
                   help="a baked voxel's colour: sh1-grey (default), a colour plus a view-dependent sheen shared by "
                        "the channels (8 bytes a voxel, one texel); diffuse: the colour alone (4 bytes)")
    s.add_argument("--bake-min-code", type=_positive_int, default=None,
                   help="voxels whose opacity code (1..255) is below this are baked empty (default: 1 for a bounded "
                        "scene, 16 for an unbounded one, whose fog would stop the empty-space jumps)")
    s.add_argument("--device", default="auto", help=DEVICE_HELP + ": where the field runs to bake it (--format "
                   "baked); the neural format only reads and quantizes the weights, on the CPU")
    s.set_defaults(func=cmd_export)


def _add_view(sub) -> None:
    s = sub.add_parser("view", help="serve a web bundle (or a run, exported first) and print its URL")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--bundle", help="bundle folder made by `ppo-nerf export`")
    src.add_argument("--run", help="run folder: exported to RUN/bundle first (again when a newer checkpoint exists)")
    s.add_argument("--format", choices=("neural", "baked"), default="neural",
                   help="with --run: neural (default; the field and the PPO policy in the shader, RUN/bundle) or "
                        "baked (a voxel grid, one texel fetch per sample, RUN/baked-bundle; docs/web.md)")
    _add_server_args(s)
    s.set_defaults(func=cmd_view)


def _add_bench(sub) -> None:
    from ppo_nerf.configs import PRESETS

    s = sub.add_parser("bench", help="train and evaluate presets side by side; tables and figures")
    s.add_argument("--data", required=True, help="dataset folder (Blender or instant-ngp transforms)")
    s.add_argument("--presets", default="ngp-uniform,ngp-occ,ppo-nerf,nerf",
                   help=f"comma-separated presets ({', '.join(sorted(PRESETS))})")
    s.add_argument("--downscale", type=_positive_int, default=1, help="integer image downscale")
    budget = s.add_mutually_exclusive_group()
    budget.add_argument("--max-time", type=_positive_float, default=None, help="training seconds per preset")
    budget.add_argument("--max-steps", type=_positive_int, default=None, help="training steps per preset")
    s.add_argument("--eval-views", type=_positive_int, default=None, help="evaluate only the first K test views")
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-figures", action="store_true", help="write results.json and results.md only")
    s.add_argument("--nproc", type=_positive_int, default=1,
                   help="train each preset data-parallel in N processes (torchrun on this machine; default 1)")
    s.add_argument("--output", required=True, help="folder for results.json, results.md, figures/ and runs/")
    s.set_defaults(func=cmd_bench)


def _add_demo(sub) -> None:
    from ppo_nerf.configs import PRESETS

    s = sub.add_parser("demo", help="make a scene, train, evaluate and render, end to end")
    s.add_argument("--output", default="outputs/demo", help="folder for everything the demo writes")
    s.add_argument("--preset", default="ppo-nerf", choices=sorted(PRESETS), help="method (default: ppo-nerf)")
    s.add_argument("--max-time", type=_positive_float, default=120.0, help="training seconds")
    s.add_argument("--resolution", type=_positive_int, default=64)
    s.add_argument("--device", default="auto", help=DEVICE_HELP)
    s.add_argument("--no-view", action="store_true", help="do not serve the viewer at the end")
    _add_server_args(s)
    s.set_defaults(func=cmd_demo)


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ppo-nerf", description="Fast neural view synthesis with a PPO-trained sampler.",
                                epilog=exit_codes.HELP)
    p.add_argument("--debug", action="store_true", help="show the traceback of an error (also PPO_NERF_DEBUG=1)")
    sub = p.add_subparsers(dest="command", required=True)
    _add_make_scene(sub)
    _add_process_data(sub)
    _add_train(sub)
    _add_eval(sub)
    _add_samplers(sub)
    _add_render(sub)
    _add_export(sub)
    _add_view(sub)
    _add_bench(sub)
    _add_demo(sub)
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
        return exit_codes.USER_ERROR
    except KeyboardInterrupt:
        print(f"ppo-nerf {args.command}: interrupted", file=sys.stderr)
        return exit_codes.SIGINT
    except TrainingError as e:
        if debug:
            traceback.print_exc()
        print(f"ppo-nerf {args.command}: failed: {e}", file=sys.stderr)
        return exit_codes.FAILURE
    except Exception as e:  # a bug, not the user's doing: one line, the traceback on request
        if debug:
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"ppo-nerf {args.command}: internal error: {type(e).__name__}: {first[:300]} "
              f"(run with --debug for the traceback)", file=sys.stderr)
        return exit_codes.FAILURE


if __name__ == "__main__":
    raise SystemExit(main())
