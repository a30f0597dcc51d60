"""Entry point of the data layer: ``load_dataset(path, split, downscale)``.

The format is detected from the folder: ``transforms_{split}.json`` -> Blender /
NeRF-synthetic (:mod:`ppo_nerf.data.blender`); otherwise ``transforms.json`` ->
instant-ngp / nerfstudio (:mod:`ppo_nerf.data.instant_ngp`). Every bad input raises
:class:`ppo_nerf.errors.DatasetError` with one line naming the file and the problem.

Images of one split may differ in size only in the instant-ngp format, where each frame has its own
intrinsics (a phone held two ways): ``SceneDataset.images`` is then a list of (H_i, W_i, 4) tensors
instead of one (N, H, W, 4) tensor, and ``cameras.widths`` / ``heights`` hold each frame's size.

``downscale N`` box-filters premultiplied RGBA over N x N blocks (see
:func:`ppo_nerf.data.images.downscale_area`); sizes not divisible by N are floored by
cropping the bottom rows / right columns, and intrinsics are divided by N.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppo_nerf.data.blender import ParsedSplit, parse_blender, to_float32
from ppo_nerf.data.cameras import Cameras, focal_from_fov
from ppo_nerf.data.images import composite, downscale_area, read_image
from ppo_nerf.data.instant_ngp import parse_instant_ngp
from ppo_nerf.errors import DatasetError


@dataclass
class SceneDataset:
    """One split of a dataset, images in memory."""

    images: torch.Tensor | list[torch.Tensor]  # (N, H, W, 4) float32 in [0, 1], straight alpha; a list where sizes differ
    cameras: Cameras
    names: list[str]  # frame names (file stems), e.g. "r_0"
    aabb: torch.Tensor  # (2, 3) float32 scene box min / max
    path: str  # dataset folder
    split: str
    aabb_scale: float = 1.0  # instant-ngp's aabb_scale (1 for Blender): above 1, the scene is unbounded
    depths: list[torch.Tensor] | None = None  # per image (n_i, 3): x, y (pixels, centres at +0.5) and the
    # distance along the unit ray there, of its positions of known depth; read only where asked
    # (load_dataset's depth) and the frames name depth maps

    @property
    def centre(self) -> torch.Tensor:
        """The scene box's centre (3,)."""
        return 0.5 * (self.aabb[0] + self.aabb[1])

    @property
    def inner_aabb(self) -> torch.Tensor:
        """The object's box (2, 3): the scene box shrunk by ``aabb_scale`` about its centre."""
        return self.centre + (self.aabb - self.centre) / self.aabb_scale

    @property
    def focal(self) -> float:
        """The cameras' median focal length in pixels."""
        return float(self.cameras.fx.median())

    @property
    def camera_distance(self) -> float:
        """The cameras' median distance from the scene box's centre."""
        return float((self.cameras.c2w[:, :3, 3] - self.centre).norm(dim=-1).median())

    def rgb(self, background: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """Images composited on ``background`` (3,): rgb * a + bg * (1 - a) -> (N, H, W, 3) (a list where sizes differ)."""
        if isinstance(self.images, list):
            return [composite(img, torch.as_tensor(background, dtype=img.dtype).reshape(3)) for img in self.images]
        bg = torch.as_tensor(background, dtype=self.images.dtype, device=self.images.device).reshape(3)
        return composite(self.images, bg)

    def __len__(self) -> int:
        return len(self.images)


def _list_missing(paths: list[Path]) -> str:
    shown = ", ".join(str(p) for p in paths[:5])
    return shown + (f" and {len(paths) - 5} more" if len(paths) > 5 else "")


def _resolve_intrinsics(parsed: ParsedSplit, i: int, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of the loaded (not yet downscaled) image size."""
    w = parsed.w[i] or width
    h = parsed.h[i] or height
    fx = parsed.fl_x[i]
    fy = parsed.fl_y[i]
    if fx is None and parsed.angle_x[i] is not None:
        fx = focal_from_fov(w, parsed.angle_x[i])
    if fy is None and parsed.angle_y[i] is not None:
        fy = focal_from_fov(h, parsed.angle_y[i])
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    cx = parsed.cx[i] if parsed.cx[i] is not None else w / 2
    cy = parsed.cy[i] if parsed.cy[i] is not None else h / 2
    sx, sy = width / w, height / h  # declared w/h may differ from the files' size
    return fx * sx, fy * sy, cx * sx, cy * sy


def _read_images(parsed: ParsedSplit, split: str, downscale: int, mixed_sizes: bool
                 ) -> tuple[list[np.ndarray], list[tuple[int, int]]]:
    """The split's images (H, W, 4), downscaled, and each one's (width, height) before the downscale.
    Blender's format has one camera angle for all frames, so there the sizes must agree."""
    images, sizes = [], []
    for p in parsed.image_paths:
        img = read_image(p)  # (H, W, 4)
        h, w = img.shape[:2]
        if sizes and (w, h) != sizes[0] and not mixed_sizes:
            raise DatasetError(
                f"{p}: image is {w}x{h} but {parsed.image_paths[0]} is {sizes[0][0]}x{sizes[0][1]} "
                f"(all images of split '{split}' must have one size)"
            )
        if downscale > 1:
            try:
                img = downscale_area(img, downscale)
            except ValueError as e:
                raise DatasetError(f"{p}: {e}") from None
        images.append(img)
        sizes.append((w, h))
    return images, sizes


def load_dataset(path: str | os.PathLike, split: str = "train", downscale: int = 1, depth: bool = False) -> SceneDataset:
    """Loads one split of a Blender or instant-ngp/nerfstudio dataset folder; with ``depth``, also the
    frames' depth maps where the instant-ngp file names them (``SceneDataset.depths``)."""
    folder = Path(path)
    if not folder.exists():
        raise DatasetError(f"{folder}: dataset folder not found")
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder (expected a dataset folder with transforms*.json)")
    try:
        os.listdir(folder)
    except OSError as e:
        raise DatasetError(f"{folder}: cannot read dataset folder ({e.strerror or e})") from None
    if not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{folder}: downscale must be a positive integer, got {downscale!r}")

    blender_json = folder / f"transforms_{split}.json"
    ngp_json = folder / "transforms.json"
    if blender_json.is_file():
        parsed = parse_blender(folder, split)
    elif ngp_json.is_file():
        parsed = parse_instant_ngp(folder, split)
    else:
        raise DatasetError(f"{folder}: no transforms file (looked for {blender_json.name} and {ngp_json.name})")

    missing = [p for p in parsed.image_paths if not p.is_file()]
    if missing:
        raise DatasetError(
            f"{parsed.json_path}: {len(missing)} of {len(parsed.image_paths)} frame images missing: "
            f"{_list_missing(missing)}"
        )

    images, sizes = _read_images(parsed, split, downscale, mixed_sizes=not blender_json.is_file())
    intr = to_float32([_resolve_intrinsics(parsed, i, w, h) for i, (w, h) in enumerate(sizes)],
                      "intrinsics (fl_x fl_y cx cy, scaled to the images)", parsed.json_path)
    cameras = Cameras(
        c2w=torch.from_numpy(parsed.c2w.astype(np.float32)),
        fx=torch.from_numpy(intr[:, 0].copy()),
        fy=torch.from_numpy(intr[:, 1].copy()),
        cx=torch.from_numpy(intr[:, 2].copy()),
        cy=torch.from_numpy(intr[:, 3].copy()),
        width=sizes[0][0],
        height=sizes[0][1],
        distortion=None if parsed.distortion is None else torch.from_numpy(parsed.distortion.copy()),
        widths=torch.tensor([w for w, _ in sizes]),
        heights=torch.tensor([h for _, h in sizes]),
    ).downscaled(downscale)
    # the parsers accept positive focal lengths only, but float32 (and the downscale) round 1e-45 to 0
    zero = torch.nonzero((cameras.fx <= 0) | (cameras.fy <= 0)).flatten().tolist()
    if zero:
        raise DatasetError(f"{parsed.json_path}: frame {parsed.names[zero[0]]}: focal length "
                           f"{float(intr[zero[0], 0]):g} x {float(intr[zero[0], 1]):g} pixels is 0 in float32")

    one_size = len({img.shape for img in images}) == 1
    depths = _read_depths(parsed, images, sizes, downscale) if depth and parsed.depth_paths is not None else None
    return SceneDataset(
        images=torch.from_numpy(np.stack(images)) if one_size else [torch.from_numpy(img) for img in images],
        cameras=cameras,
        names=parsed.names,
        aabb=torch.from_numpy(parsed.aabb.astype(np.float32)),
        path=str(folder),
        split=split,
        aabb_scale=parsed.aabb_scale,
        depths=depths,
    )


def _read_depths(parsed: ParsedSplit, images: list[np.ndarray], sizes: list[tuple[int, int]],
                 downscale: int) -> list[torch.Tensor]:
    """Each frame's pixels of known depth as (n, 3) rows: x, y (the image's pixels, downscaled; pixel
    centres at +0.5) and the distance along the unit ray there. A map k times its image's size (the
    sparse maps of capture/sparse_depth.py) holds k x k positions per pixel."""
    out = []
    for path, img, (w0, h0) in zip(parsed.depth_paths, images, sizes):
        if path is None:
            out.append(torch.zeros(0, 3))
            continue
        if not path.is_file():
            raise DatasetError(f"{path}: depth map missing (named by {parsed.json_path.name})")
        raw = read_image(path)[..., 0]
        k = raw.shape[1] // w0
        if k < 1 or raw.shape[1] != k * w0 or raw.shape[0] != k * h0:
            raise DatasetError(f"{path}: depth map of {raw.shape[1]}x{raw.shape[0]} for an image of {w0}x{h0} "
                               "(expected the image's size or a whole multiple of it)")
        rows, cols = np.nonzero(raw > 0)
        d = raw[rows, cols].astype(np.float64) * 65535.0 / parsed.depth_scale
        scale = 1.0 / (k * downscale)
        inside = ((cols + 0.5) * scale < img.shape[1]) & ((rows + 0.5) * scale < img.shape[0])  # floored sizes
        pts = np.stack([(cols + 0.5) * scale, (rows + 0.5) * scale, d], 1)[inside]
        out.append(torch.from_numpy(pts.astype(np.float32)))
    return out