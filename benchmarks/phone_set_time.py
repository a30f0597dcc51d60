"""process-data's time on a set of photos at phone resolution, with the poses checked against known ones.

No phone set of fifty photos ships with the project, so this makes one from a generated room
(``ppo-nerf make-scene --environment``, whose poses are known): each view is enlarged ``--upscale``
times with Lanczos and saved as a JPEG (quality 92), as a phone stores its photos. SIFT then runs on
images of phone size (the pyramid's cost is the size's, whatever the detail), but an enlarged
render has less fine detail than a photo, so it may keep fewer features than a photo would: the
features kept per image are reported, and the matching cost follows them. The recovered camera
centres are mapped onto the known ones by the best similarity (Umeyama); rotation errors in degrees
and centre errors as a share of the camera spread (RMS distance of the known centres from their
centroid). Writes the JSON given with ``--out``.

    ppo-nerf make-scene --environment --resolution 1008 --views 50 --output /tmp/room1008
    flock /tmp/ppo_bench.lock python benchmarks/phone_set_time.py --scene /tmp/room1008 --upscale 3 \\
        --out docs/results/process_data_phone50.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ppo_nerf.capture import poses as P
from ppo_nerf.capture.process import ProcessConfig, process_data

sys.path.insert(0, str(Path(__file__).resolve().parent))
from buddha_poses import add_sfm_flags, cpu_model  # noqa: E402


def phone_photos(scene: Path, out: Path, upscale: int) -> tuple[list[str], tuple[int, int]]:
    """Every image of ``scene/images`` enlarged ``upscale`` times into ``out`` as STEM.jpg; returns the
    stems and the photos' size."""
    from PIL import Image

    out.mkdir(parents=True)
    stems, size = [], (0, 0)
    for p in sorted((scene / "images").glob("*.png"), key=lambda q: (len(q.stem), q.stem)):
        with Image.open(p) as im:
            im = im.convert("RGB")
            size = (im.width * upscale, im.height * upscale)
            im.resize(size, Image.Resampling.LANCZOS).save(out / f"{p.stem}.jpg", quality=92)
        stems.append(p.stem)
    return stems, size


def compare(dataset: Path, scene: Path) -> dict:
    truth = json.loads((scene / "transforms.json").read_text())
    want = {Path(f["file_path"]).stem: np.array(f["transform_matrix"], dtype=np.float64) for f in truth["frames"]}
    meta = json.loads((dataset / "transforms.json").read_text())
    names = [Path(f["file_path"]).stem for f in meta["frames"]]
    got = np.array([f["transform_matrix"] for f in meta["frames"]], dtype=np.float64)  # both OpenGL
    want_m = np.stack([want[n] for n in names])
    s, r, t = P.umeyama(got[:, :3, 3], want_m[:, :3, 3])
    rot = P.rotation_error_deg(r @ got[:, :3, :3], want_m[:, :3, :3])
    all_c = np.stack([m[:3, 3] for m in want.values()])
    spread = float(np.sqrt(((all_c - all_c.mean(0)) ** 2).sum(1).mean()))
    pos = np.linalg.norm(s * got[:, :3, 3] @ r.T + t - want_m[:, :3, 3], axis=1) / spread
    return {"rotation_error_deg": {"max": float(rot.max()), "median": float(np.median(rot))},
            "position_error_share_of_spread": {"max": float(pos.max()), "median": float(np.median(pos))},
            "within_1_deg_and_2_percent": int(((rot <= 1.0) & (pos <= 0.02)).sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, required=True, help="a make-scene --environment folder")
    ap.add_argument("--upscale", type=int, default=3)
    add_sfm_flags(ap)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        stems, size = phone_photos(args.scene, Path(tmp) / "photos", args.upscale)
        prepare = time.perf_counter() - t
        cfg = ProcessConfig(output=Path(tmp) / "out", images=Path(tmp) / "photos", max_size=args.max_size,
                            feature_size=args.feature_size, max_features=args.max_features,
                            guided_matching=args.guided_matching, first_octave=args.first_octave)
        result = process_data(cfg, log=print)
        print(result.summary())
        rec = json.loads((cfg.output / "process_data.json").read_text())  # the settings as decided
        report = {"command": "flock /tmp/ppo_bench.lock python benchmarks/" + Path(sys.argv[0]).name + " "
                             + " ".join(a if not a.startswith("/") else "SCENE" for a in sys.argv[1:]),
                  "data": f"{len(stems)} views of `make-scene --environment` enlarged {args.upscale}x to "
                          f"{size[0]}x{size[1]} JPEGs (seconds to make them, not counted: {prepare:.1f})",
                  "registered": len(result.registered), "n_images": result.n_images,
                  "unregistered": result.unregistered, "mean_reprojection_error_px": result.mean_reprojection_error,
                  "seconds": result.seconds,
                  "features_per_image": rec["features_per_image"],
                  "settings": {"max_size": args.max_size, "feature_size": args.feature_size,
                               **{k: rec[k] for k in ("max_features", "first_octave", "guided_matching")}},
                  **compare(cfg.output, args.scene),
                  "machine": f"{cpu_model()}, {os.cpu_count()} CPUs"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: report[k] for k in ("registered", "n_images", "seconds", "within_1_deg_and_2_percent")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
