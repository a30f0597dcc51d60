"""process-data on the buddha photos against the dataset's own calibration.

Runs ``process-data --images ../shared/data/buddha/images`` (the settings given here), decomposes
each photo's projection matrix ``P = K [R | t]`` (``projections/NNNNN_P.txt``: OpenCV, pixels of
the 2736x1540 photos) into its camera-to-world rotation and centre, maps the recovered camera
centres onto the calibrated ones by the best similarity (Umeyama) and reports the rotation error
of every registered photo (degrees) and its centre's error as a share of the camera spread (the
RMS distance of the calibrated centres from their centroid). Also the calibrated and recovered
focal length at the copies' size. Writes the JSON given with ``--out``.

``--turn-every K`` makes a mixed-orientation set of the same photos: every K-th one is re-saved
(JPEG, quality 95) with EXIF orientation 6, as a phone held upright stores it, so that it is shown,
and registered, a quarter turn clockwise (1540x2736); its calibration is turned with it.

    flock /tmp/ppo_bench.lock python benchmarks/buddha_poses.py --max-size 480 \\
        --out docs/results/process_data_buddha_480.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

from ppo_nerf.capture import poses as P
from ppo_nerf.capture.process import ProcessConfig, process_data

DATA = Path(os.environ.get("PPO_NERF_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").is_file() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def rq(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (3, 3) = R Q with R upper triangular and Q orthogonal (a QR decomposition of the flipped transpose)."""
    flip = np.flipud(np.eye(3))
    q, r = np.linalg.qr((flip @ a).T)
    return flip @ r.T @ flip, flip @ q.T


def decompose(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P (3, 4) -> K (3, 3) with a positive diagonal, the world-to-camera rotation R, the centre C."""
    k, r = rq(p[:, :3])
    signs = np.diag(np.sign(np.diag(k)))
    k, r = k @ signs, signs @ r
    if np.linalg.det(r) < 0:  # P is defined up to scale, a negative one included
        r, p = -r, -p
    centre = -np.linalg.solve(p[:, :3], p[:, 3])
    return k / k[2, 2], r, centre


def calibration(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Photo stem -> (K, camera-to-world rotation in OpenCV, centre)."""
    out = {}
    for f in sorted((folder / "projections").glob("*_P.txt")):
        k, r, c = decompose(np.loadtxt(f))
        out[f.name[:-len("_P.txt")]] = (k, r.T, c)
    return out


QUARTER_CW = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""OpenCV camera coordinates of an image turned a quarter clockwise, from the untouched image's:
pixel (u, v) of a W x H image goes to (H - 1 - v, u), so x' = -y and y' = x."""


def turned_photos(folder: Path, out: Path, every: int) -> list[str]:
    """``out`` holds the photos of ``folder``: every ``every``-th (from the first) as a JPEG with EXIF
    orientation 6, the others as links. Returns the stems of the turned ones."""
    from PIL import Image

    out.mkdir(parents=True)
    turned = []
    for i, p in enumerate(sorted(folder.glob("*.jpg"))):
        if i % every:
            os.symlink(p.resolve(), out / p.name)
            continue
        with Image.open(p) as im:
            exif = im.getexif()
            exif[274] = 6  # Orientation: rotate 90 CW to display
            im.save(out / p.name, quality=95, exif=exif.tobytes())
        turned.append(p.stem)
    return turned


def turn_calibration(calib: dict, turned: list[str]) -> dict:
    """The calibration of the photos as they are shown: each turned one's camera rolled a quarter."""
    out = dict(calib)
    for n in turned:
        k, c2w, c = calib[n]
        out[n] = (k, c2w @ QUARTER_CW.T, c)  # R_w2c' = Q R_w2c, so c2w' = c2w Q^T
    return out


def compare(dataset: Path, calib: dict) -> dict:
    meta = json.loads((dataset / "transforms.json").read_text())
    names = [Path(f["file_path"]).stem for f in meta["frames"]]
    got = P.opencv_to_opengl(np.array([f["transform_matrix"] for f in meta["frames"]]))  # OpenGL -> OpenCV
    want_r = np.stack([calib[n][1] for n in names])
    want_c = np.stack([calib[n][2] for n in names])
    s, r, t = P.umeyama(got[:, :3, 3], want_c)
    rot = P.rotation_error_deg(r @ got[:, :3, :3], want_r)
    all_c = np.stack([v[2] for v in calib.values()])
    spread = float(np.sqrt(((all_c - all_c.mean(0)) ** 2).sum(1).mean()))
    pos = np.linalg.norm(s * got[:, :3, 3] @ r.T + t - want_c, axis=1) / spread
    frame = meta["frames"][0]
    scale = max(frame.get("w", meta.get("w", 0)), frame.get("h", meta.get("h", 0))) / 2736.0
    return {"registered_names": names, "rotation_error_deg": {"max": float(rot.max()), "mean": float(rot.mean())},
            "per_image": {n: {"rotation_error_deg": float(a), "position_error_share_of_spread": float(b)}
                          for n, a, b in zip(names, rot, pos)},
            "within_1_deg_and_2_percent": int(((rot <= 1.0) & (pos <= 0.02)).sum()),
            "position_error_share_of_spread": {"max": float(pos.max()), "mean": float(pos.mean())},
            "spread": "RMS distance of the 13 calibrated camera centres from their centroid",
            "focal_px_at_copy_size": {"recovered": frame.get("fl_x", meta.get("fl_x")),
                                      "calibrated": float(np.median([calib[n][0][0, 0] for n in names]) * scale)}}


def add_sfm_flags(ap: argparse.ArgumentParser) -> None:
    """process-data's copy size and SfM settings, as flags of a benchmark (None: process-data's choice)."""
    ap.add_argument("--max-size", type=int, default=480)
    ap.add_argument("--feature-size", type=int, default=3200)
    ap.add_argument("--max-features", type=int, default=None, help="None: process-data's choice")
    ap.add_argument("--first-octave", type=int, choices=(-1, 0), default=None, help="None: process-data's choice")
    ap.add_argument("--guided-matching", action=argparse.BooleanOptionalAction, default=None,
                    help="None: process-data's choice")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sfm_flags(ap)
    ap.add_argument("--min-pose-inliers", type=int, default=50)
    ap.add_argument("--turn-every", type=int, default=0, help="turn every K-th photo a quarter (EXIF 6); 0: none")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    folder = DATA / "buddha"
    calib = calibration(folder)
    with tempfile.TemporaryDirectory() as tmp:
        images, turned = folder / "images", []
        if args.turn_every > 0:
            images = Path(tmp) / "photos"
            turned = turned_photos(folder / "images", images, args.turn_every)
            calib = turn_calibration(calib, turned)
        cfg = ProcessConfig(output=Path(tmp) / "buddha", images=images, max_size=args.max_size,
                            feature_size=args.feature_size, max_features=args.max_features,
                            first_octave=args.first_octave, guided_matching=args.guided_matching,
                            min_pose_inliers=args.min_pose_inliers)
        result = process_data(cfg, log=print)
        print(result.summary())
        rec = json.loads((cfg.output / "process_data.json").read_text())  # the settings as decided
        report = {"command": "flock /tmp/ppo_bench.lock python " + " ".join(sys.argv),
                  "data": "buddha: 13 photos at 2736x1540 (AliceVision Buddha, CC-BY 4.0)",
                  "registered": len(result.registered), "n_images": result.n_images,
                  "turned_a_quarter": turned, "unregistered": result.unregistered,
                  "mean_reprojection_error_px": result.mean_reprojection_error,
                  "seconds": result.seconds, "features_per_image": sorted(result.features),
                  "settings": {"max_size": args.max_size, "feature_size": args.feature_size,
                               "min_pose_inliers": args.min_pose_inliers,
                               **{k: rec[k] for k in ("max_features", "first_octave", "guided_matching")}},
                  **compare(cfg.output, calib),
                  "machine": f"{cpu_model()}, {os.cpu_count()} CPUs (shared with other "
                             "developers' jobs; the times may be longer than on an idle machine)"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: report[k] for k in ("registered", "within_1_deg_and_2_percent", "rotation_error_deg",
                                             "position_error_share_of_spread")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
