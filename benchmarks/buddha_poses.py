"""process-data on the buddha photos against the dataset's own calibration.

Runs ``process-data --images ../shared/data/buddha/images`` (the settings given here), decomposes
each photo's projection matrix ``P = K [R | t]`` (``projections/NNNNN_P.txt``: OpenCV, pixels of
the 2736x1540 photos) into its camera-to-world rotation and centre, maps the recovered camera
centres onto the calibrated ones by the best similarity (Umeyama) and reports the rotation error
of every registered photo (degrees) and its centre's error as a share of the camera spread (the
RMS distance of the calibrated centres from their centroid). Also the calibrated and recovered
focal length at the copies' size. Writes the JSON given with ``--out``.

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
    scale = meta["frames"][0]["w"] / 2736.0
    return {"registered_names": names, "rotation_error_deg": {"max": float(rot.max()), "mean": float(rot.mean())},
            "per_image": {n: {"rotation_error_deg": float(a), "position_error_share_of_spread": float(b)}
                          for n, a, b in zip(names, rot, pos)},
            "within_1_deg_and_2_percent": int(((rot <= 1.0) & (pos <= 0.02)).sum()),
            "position_error_share_of_spread": {"max": float(pos.max()), "mean": float(pos.mean())},
            "spread": "RMS distance of the 13 calibrated camera centres from their centroid",
            "focal_px_at_copy_size": {"recovered": meta["frames"][0]["fl_x"],
                                      "calibrated": float(np.median([calib[n][0][0, 0] for n in names]) * scale)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-size", type=int, default=480)
    ap.add_argument("--feature-size", type=int, default=3200)
    ap.add_argument("--max-features", type=int, default=8192)
    ap.add_argument("--no-guided-matching", dest="guided_matching", action="store_false")
    ap.add_argument("--min-pose-inliers", type=int, default=50)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    folder = DATA / "buddha"
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ProcessConfig(output=Path(tmp) / "buddha", images=folder / "images", max_size=args.max_size,
                            feature_size=args.feature_size, max_features=args.max_features,
                            guided_matching=args.guided_matching, min_pose_inliers=args.min_pose_inliers)
        result = process_data(cfg, log=print)
        print(result.summary())
        report = {"command": "flock /tmp/ppo_bench.lock python " + " ".join(sys.argv),
                  "data": "buddha: 13 photos at 2736x1540 (AliceVision Buddha, CC-BY 4.0)",
                  "registered": len(result.registered), "n_images": result.n_images,
                  "unregistered": result.unregistered, "mean_reprojection_error_px": result.mean_reprojection_error,
                  "seconds": result.seconds, "settings": {"max_size": args.max_size, "feature_size": args.feature_size,
                                                          "max_features": args.max_features,
                                                          "guided_matching": args.guided_matching,
                                                          "min_pose_inliers": args.min_pose_inliers},
                  **compare(cfg.output, calibration(folder)),
                  "machine": f"{cpu_model()}, {os.cpu_count()} CPUs (shared with other "
                             "developers' jobs; the times may be longer than on an idle machine)"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: report[k] for k in ("registered", "within_1_deg_and_2_percent", "rotation_error_deg",
                                             "position_error_share_of_spread")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
