"""Dataset parsing (Blender, instant-ngp), image conversion, area downscale and error messages."""

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from ppo_nerf.data.dataset import SceneDataset, load_dataset
from ppo_nerf.data.images import downscale_area, read_image, to_rgba_float, write_png
from ppo_nerf.data.scene_generator import make_scene
from ppo_nerf.errors import DatasetError

ANGLE = 0.6911112070083618


def _pose(tx=0.0, ty=0.0, tz=4.0):
    m = np.eye(4)
    m[:3, 3] = [tx, ty, tz]
    return m.tolist()


def _rgba(h, w, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, size=(h, w, 4), dtype=np.uint8)
    a[..., 3] = np.where(rng.random((h, w)) < 0.3, 0, a[..., 3])  # some fully transparent pixels
    return a


def _blender(root: Path, n=3, size=(8, 6), split="train", frames=None, meta=None):
    """A hand-written Blender split: n RGBA PNGs of size (w, h)."""
    (root / split).mkdir(parents=True, exist_ok=True)
    w, h = size
    if frames is None:
        frames = []
        for i in range(n):
            write_png(root / split / f"r_{i}.png", _rgba(h, w, i))
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": _pose(i)})
    data = {"camera_angle_x": ANGLE, "frames": frames}
    data.update(meta or {})
    (root / f"transforms_{split}.json").write_text(json.dumps(data))
    return root


def _error(path, split="train", **kw) -> str:
    with pytest.raises(DatasetError) as e:
        load_dataset(path, split, **kw)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ----------------------------------------------------------------------------- Blender


def test_blender_generated_scene(tmp_path):
    root = make_scene(tmp_path / "scene", n_train=3, n_val=1, n_test=2, resolution=16)
    ds = load_dataset(root, "train")
    assert isinstance(ds, SceneDataset) and len(ds) == 3
    assert ds.images.shape == (3, 16, 16, 4) and ds.images.dtype == torch.float32
    assert ds.names == ["r_0", "r_1", "r_2"]
    assert ds.split == "train" and ds.path == str(root)
    torch.testing.assert_close(ds.aabb, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    cams = ds.cameras
    assert (cams.width, cams.height) == (16, 16) and cams.distortion is None
    assert float(cams.fx[0]) == pytest.approx(0.5 * 16 / math.tan(0.5 * ANGLE), rel=1e-6)
    assert float(cams.cx[0]) == 8.0 and float(cams.cy[0]) == 8.0
    meta = json.loads((root / "transforms_train.json").read_text())
    torch.testing.assert_close(cams.c2w[1], torch.tensor(meta["frames"][1]["transform_matrix"]))
    assert len(load_dataset(root, "test")) == 2 and len(load_dataset(root, "val")) == 1
    # the box composites
    rgb = ds.rgb(torch.tensor([1.0, 1.0, 1.0]))
    assert rgb.shape == (3, 16, 16, 3)
    a = ds.images[..., 3:4]
    torch.testing.assert_close(rgb, ds.images[..., :3] * a + (1 - a))


def test_blender_file_path_with_extension(tmp_path):
    (tmp_path / "train").mkdir()
    write_png(tmp_path / "train" / "a.png", _rgba(4, 4))
    _blender(tmp_path, frames=[{"file_path": "train/a.png", "transform_matrix": _pose()}])
    ds = load_dataset(tmp_path)
    assert ds.names == ["a"]


# ----------------------------------------------------------------------------- instant-ngp


def _ngp(root: Path, n=10, w=8, h=6):
    root.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir()
    frames = []
    for i in range(n):
        rgb = _rgba(h, w, i)[..., :3]
        if i % 2:
            name = f"images/f_{i:03d}.jpg"
            iio.imwrite(root / name, rgb, quality=95)
        else:
            name = f"images/f_{i:03d}.png"
            write_png(root / name, rgb)
        frames.append({"file_path": name, "transform_matrix": _pose(i)})
    if n > 5:
        frames[3]["fl_x"] = 20.0  # per-frame override (fl_y follows the top level)
        frames[3]["cx"] = 3.0
        frames[5]["k1"] = 0.2  # per-frame distortion override
    data = {"fl_x": 10.0, "fl_y": 11.0, "cx": 4.5, "cy": 2.5, "w": w, "h": h,
            "k1": -0.1, "k2": 0.01, "p1": 0.001, "p2": -0.002, "aabb_scale": 2, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    return root


def test_instant_ngp_split_intrinsics_distortion(tmp_path):
    root = _ngp(tmp_path / "ngp")
    test = load_dataset(root, "test")
    assert test.names == ["f_000", "f_008"]  # every 8th frame, from 0
    assert load_dataset(root, "val").names == test.names
    train = load_dataset(root, "train")
    assert train.names == [f"f_{i:03d}" for i in (1, 2, 3, 4, 5, 6, 7, 9)]
    assert train.images.shape == (8, 6, 8, 4)
    torch.testing.assert_close(train.images[..., 3], torch.ones(8, 6, 8))  # no alpha -> 1
    cams = train.cameras
    assert cams.fx.tolist() == [10.0, 10.0, 20.0, 10.0, 10.0, 10.0, 10.0, 10.0]
    assert cams.fy.tolist() == [11.0] * 8
    assert cams.cx.tolist() == [4.5, 4.5, 3.0, 4.5, 4.5, 4.5, 4.5, 4.5]
    assert cams.cy.tolist() == [2.5] * 8
    assert cams.distortion.shape == (8, 4)
    torch.testing.assert_close(cams.distortion[0], torch.tensor([-0.1, 0.01, 0.001, -0.002]))
    torch.testing.assert_close(cams.distortion[4], torch.tensor([0.2, 0.01, 0.001, -0.002]))  # frame 5
    torch.testing.assert_close(cams.c2w[2], torch.tensor(_pose(3), dtype=torch.float32))
    torch.testing.assert_close(train.aabb, torch.tensor([[-3.0] * 3, [3.0] * 3]))
    # PNG frames decode exactly
    want = torch.from_numpy(_rgba(6, 8, 2)[..., :3].astype(np.float32) / 255)
    torch.testing.assert_close(train.images[1, ..., :3], want)


def test_instant_ngp_camera_angle_and_defaults(tmp_path):
    root = tmp_path / "ngp2"
    root.mkdir()
    write_png(root / "a.png", _rgba(6, 8))
    data = {"camera_angle_x": ANGLE, "frames": [{"file_path": "a.png", "transform_matrix": _pose()}]}
    (root / "transforms.json").write_text(json.dumps(data))
    ds = load_dataset(root, "test")
    assert float(ds.cameras.fx[0]) == pytest.approx(0.5 * 8 / math.tan(0.5 * ANGLE), rel=1e-6)
    assert float(ds.cameras.fy[0]) == float(ds.cameras.fx[0])
    assert (float(ds.cameras.cx[0]), float(ds.cameras.cy[0])) == (4.0, 3.0)
    assert ds.cameras.distortion is None
    torch.testing.assert_close(ds.aabb, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    msg = _error(root, "train")  # 1 frame: all of it is test
    assert "transforms.json" in msg and "no frames" in msg


# ----------------------------------------------------------------------------- downscale


def test_downscale_premultiplied_commutes_with_compositing():
    rng = np.random.default_rng(1)
    img = rng.random((2, 8, 12, 4)).astype(np.float32)
    img[..., 3] = np.where(rng.random((2, 8, 12)) < 0.4, 0.0, img[..., 3])
    img[0, :4, :4, 3] = 0.0  # a fully transparent block
    bg = np.array([0.2, 0.7, 0.4], np.float32)

    def comp(x):
        return x[..., :3] * x[..., 3:] + bg * (1 - x[..., 3:])

    small = downscale_area(img, 4)
    assert small.shape == (2, 2, 3, 4)
    box = comp(img).reshape(2, 2, 4, 3, 4, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(comp(small), box, atol=1e-6)
    np.testing.assert_allclose(small[..., 3], img[..., 3].reshape(2, 2, 4, 3, 4).mean(axis=(2, 4)), atol=1e-6)
    assert (small[0, 0, 0] == 0).all()
    # sizes not divisible: floored, bottom/right cropped
    odd = downscale_area(img[:, :7, :11], 4)
    assert odd.shape == (2, 1, 2, 4)
    np.testing.assert_allclose(odd, small[:, :1, :2], atol=1e-6)


def test_load_dataset_downscale(tmp_path):
    root = _blender(tmp_path, n=2, size=(10, 9))
    full = load_dataset(root)
    half = load_dataset(root, downscale=2)
    assert half.images.shape == (2, 4, 5, 4)
    assert (half.cameras.width, half.cameras.height) == (5, 4)
    assert float(half.cameras.fx[0]) == pytest.approx(float(full.cameras.fx[0]) / 2)
    assert float(half.cameras.cx[0]) == pytest.approx(2.5) and float(half.cameras.cy[0]) == pytest.approx(2.25)
    bg = torch.tensor([1.0, 1.0, 1.0])
    box = full.rgb(bg)[:, :8, :10].reshape(2, 4, 2, 5, 2, 3).mean(dim=(2, 4))
    torch.testing.assert_close(half.rgb(bg), box, atol=1e-5, rtol=0)
    assert "downscale" in _error(root, downscale=0)


# ----------------------------------------------------------------------------- images


def test_image_formats(tmp_path):
    rng = np.random.default_rng(2)
    g16 = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    cases = {
        "rgb16.png": rng.integers(0, 65536, (5, 7, 3), dtype=np.uint16),
        "rgba16.png": rng.integers(0, 65536, (5, 7, 4), dtype=np.uint16),
        "ga16.png": rng.integers(0, 65536, (5, 7, 2), dtype=np.uint16),
        "g16.png": g16,
        "g8.png": rng.integers(0, 256, (5, 7), dtype=np.uint8),
        "ga8.png": rng.integers(0, 256, (5, 7, 2), dtype=np.uint8),
        "rgb8.png": rng.integers(0, 256, (5, 7, 3), dtype=np.uint8),
        "rgba8.png": rng.integers(0, 256, (5, 7, 4), dtype=np.uint8),
    }
    for name, a in cases.items():
        write_png(tmp_path / name, a)
        got = read_image(tmp_path / name)
        assert got.shape == (5, 7, 4) and got.dtype == np.float32, name
        full = a.astype(np.float64) / (65535 if a.dtype == np.uint16 else 255)
        full = full[..., None] if full.ndim == 2 else full
        c = full.shape[2]
        if c in (1, 2):
            for k in range(3):
                np.testing.assert_allclose(got[..., k], full[..., 0], atol=1e-6, err_msg=name)
        else:
            np.testing.assert_allclose(got[..., :3], full[..., :3], atol=1e-6, err_msg=name)
        want_a = full[..., -1] if c in (2, 4) else np.ones((5, 7))
        np.testing.assert_allclose(got[..., 3], want_a, atol=1e-6, err_msg=name)
    # a 16-bit PNG from another encoder (Pillow, with its row filters) decodes exactly
    smooth = (np.add.outer(np.arange(40), np.arange(50)) * 600 + rng.integers(0, 50, (40, 50))).astype(np.uint16)
    iio.imwrite(tmp_path / "pil16.png", smooth)
    np.testing.assert_allclose(read_image(tmp_path / "pil16.png")[..., 0], smooth / 65535.0, atol=1e-6)
    # JPEG RGB -> alpha 1
    iio.imwrite(tmp_path / "x.jpg", cases["rgb8.png"])
    jpg = read_image(tmp_path / "x.jpg")
    assert jpg.shape == (5, 7, 4) and (jpg[..., 3] == 1).all()
    # float and bool arrays convert too
    assert to_rgba_float(np.zeros((2, 2), bool)).shape == (2, 2, 4)


# ----------------------------------------------------------------------------- errors


def test_error_missing_folder(tmp_path):
    msg = _error(tmp_path / "nope")
    assert "nope" in msg and "not found" in msg
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert "not a folder" in _error(f)


def test_error_no_transforms(tmp_path):
    msg = _error(tmp_path, "test")
    assert "no transforms file" in msg and "transforms_test.json" in msg and "transforms.json" in msg


def test_error_malformed_json(tmp_path):
    (tmp_path / "transforms_train.json").write_text('{\n  "camera_angle_x": 0.5,\n  "frames": [,]\n}')
    msg = _error(tmp_path)
    assert "transforms_train.json" in msg and "malformed JSON" in msg and "line 3" in msg and "column" in msg
    (tmp_path / "transforms_train.json").write_text("[1, 2]")
    assert "JSON object" in _error(tmp_path)


def _without_camera_angle(root: Path) -> Path:
    _blender(root, frames=[{"file_path": "./train/r_0", "transform_matrix": _pose()}])
    data = json.loads((root / "transforms_train.json").read_text())
    del data["camera_angle_x"]
    (root / "transforms_train.json").write_text(json.dumps(data))
    return root


def _frame_without_matrix(root: Path) -> Path:
    _blender(root, frames=[{"file_path": "./train/r_0", "transform_matrix": _pose()}, {"file_path": "./train/r_1"}])
    return root


def _frame_without_file_path(root: Path) -> Path:
    _blender(root, frames=[{"transform_matrix": _pose()}])
    return root


def _without_frames(root: Path) -> Path:
    (root / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.5}))
    return root


def _ngp_frame_without_focal(root: Path) -> Path:
    frames = [{"file_path": "a.png", "transform_matrix": _pose(), "fl_x": 5.0} for _ in range(3)]
    del frames[2]["fl_x"]
    (root / "transforms.json").write_text(json.dumps({"frames": frames}))
    return root


@pytest.mark.parametrize("make, words", [
    (_without_camera_angle, ("transforms_train.json", "camera_angle_x", "missing")),
    (_frame_without_matrix, ("frame 1", "transform_matrix", "missing")),
    (_frame_without_file_path, ("frame 0", "file_path")),
    (_without_frames, ("'frames'",)),
    (_ngp_frame_without_focal, ("transforms.json", "frame 2", "fl_x")),
], ids=["no camera_angle_x", "frame without matrix", "frame without file_path", "no frames", "ngp frame without fl_x"])
def test_error_missing_keys(tmp_path, make, words):
    msg = _error(make(tmp_path))
    for w in words:
        assert w in msg, (w, msg)


def test_error_missing_images(tmp_path):
    frames = [{"file_path": f"./train/r_{i}", "transform_matrix": _pose()} for i in range(8)]
    _blender(tmp_path, frames=frames)
    (tmp_path / "train").mkdir(exist_ok=True)
    write_png(tmp_path / "train" / "r_3.png", _rgba(4, 4))
    msg = _error(tmp_path)
    assert "7 of 8" in msg and "missing" in msg
    assert "r_0.png" in msg and "r_5.png" in msg and "r_6.png" not in msg and "and 2 more" in msg


def test_error_truncated_and_undecodable_image(tmp_path):
    root = _blender(tmp_path, n=2, size=(32, 32))
    p = root / "train" / "r_1.png"
    iio.imwrite(p, np.random.default_rng(0).integers(0, 256, (32, 32, 4), dtype=np.uint8))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    msg = _error(root)
    assert "r_1.png" in msg and "truncated or undecodable" in msg
    p.write_bytes(b"this is not an image at all")
    msg = _error(root)
    assert "r_1.png" in msg and "undecodable" in msg
    # a truncated 16-bit PNG (own decoder)
    q = root / "train" / "r_0.png"
    write_png(q, np.zeros((32, 32, 4), np.uint16))
    q.write_bytes(q.read_bytes()[:60])
    assert "r_0.png" in _error(root)


def test_error_mixed_sizes(tmp_path):
    root = _blender(tmp_path, n=3, size=(8, 6))
    write_png(root / "train" / "r_2.png", _rgba(5, 9))
    msg = _error(root)
    assert "r_2.png" in msg and "9x5" in msg and "8x6" in msg and "r_0.png" in msg


@pytest.mark.parametrize(
    "matrix, words",
    [
        ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "4x4"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "4x4"),
        ([[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "4x4"),
        ([[1, 0, 0, "NaN"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "non-finite"),
        ("identity", "4x4"),
    ],
)
def test_error_bad_matrix(tmp_path, matrix, words):
    root = _blender(tmp_path, n=2)
    data = json.loads((root / "transforms_train.json").read_text())
    data["frames"][1]["transform_matrix"] = matrix
    (root / "transforms_train.json").write_text(json.dumps(data).replace('"NaN"', "NaN"))
    msg = _error(root)
    assert "frame 1" in msg and "./train/r_1" in msg and "transform_matrix" in msg and words in msg


def test_error_empty_split(tmp_path):
    _blender(tmp_path, frames=[])
    msg = _error(tmp_path)
    assert "transforms_train.json" in msg and "no frames" in msg


def test_error_unknown_ngp_split(tmp_path):
    root = _ngp(tmp_path / "ngp", n=2)
    assert "unknown split" in _error(root, "holdout")


# ----------------------------------------------------------------------------- lego


def test_lego_downscale_4(lego_path):
    ds = load_dataset(lego_path, "train", downscale=4)
    assert len(ds) == 75 and ds.images.shape == (75, 100, 100, 4)
    assert (ds.cameras.width, ds.cameras.height) == (100, 100)
    assert float(ds.cameras.fx[0]) == pytest.approx(0.5 * 400 / math.tan(0.5 * ANGLE) / 4, rel=1e-5)
    assert ds.names[0] == "r_1"
    assert 0.0 < float(ds.images[..., 3].mean()) < 1.0


def _png16_filtered(path, a, ftype):
    """A 16-bit RGBA PNG with every row encoded by PNG filter ``ftype`` (0..4)."""
    import struct
    import zlib

    h, w, ch = a.shape
    bpp = 2 * ch
    rows = np.ascontiguousarray(a.astype(">u2")).view(np.uint8).reshape(h, -1).astype(np.int32)
    out = []
    for y in range(h):
        cur = rows[y]
        up = rows[y - 1] if y else np.zeros_like(cur)
        left = np.concatenate([np.zeros(bpp, np.int32), cur[:-bpp]])
        ul = np.concatenate([np.zeros(bpp, np.int32), up[:-bpp]])
        if ftype == 0:
            pred = np.zeros_like(cur)
        elif ftype == 1:
            pred = left
        elif ftype == 2:
            pred = up
        elif ftype == 3:
            pred = (left + up) // 2
        else:
            p = left + up - ul
            pa, pb, pc = abs(p - left), abs(p - up), abs(p - ul)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
        out.append(np.concatenate([[ftype], (cur - pred) % 256]).astype(np.uint8))
    raw = np.concatenate(out).tobytes()

    def chunk(t, body):
        return struct.pack(">I", len(body)) + t + body + struct.pack(">I", zlib.crc32(t + body))

    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 0))
                           + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("ftype", [0, 1, 2, 3, 4])
def test_png16_filters(tmp_path, ftype):
    a = np.random.default_rng(ftype).integers(0, 65536, (6, 5, 4), dtype=np.uint16)
    _png16_filtered(tmp_path / "f.png", a, ftype)
    np.testing.assert_allclose(read_image(tmp_path / "f.png"), a / 65535.0, atol=1e-6)


def test_composite_and_to_uint8_on_numpy_and_torch_alike():
    from ppo_nerf.data.images import composite, to_uint8

    rgba = np.array([[1.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.5]], dtype=np.float32)
    bg = np.array([0.0, 0.0, 1.0], dtype=np.float32)
    expected = np.array([[1, 0, 0], [0, 0, 1], [0, 0.5, 0.5]], dtype=np.float32)
    assert np.allclose(composite(rgba, bg), expected)
    assert torch.allclose(composite(torch.from_numpy(rgba), torch.from_numpy(bg)), torch.from_numpy(expected))
    # a per-ray background, as training uses
    assert torch.allclose(composite(torch.from_numpy(rgba), torch.ones(3, 3)), torch.tensor([[1, 0, 0], [1, 1, 1], [.5, 1, .5]]))
    values = np.array([-0.5, 0.0, 0.5 / 255, 0.499, 1.0, 2.0], dtype=np.float32)
    assert to_uint8(values).tolist() == [0, 0, 1, 127, 255, 255]
    assert to_uint8(torch.from_numpy(values)).tolist() == to_uint8(values).tolist()


# ----------------------------------------------------------------------------- found by tests/test_fuzz.py


def _edit(root: Path, json_name: str, edit) -> Path:
    """Applies ``edit(data)`` to a transforms JSON (written back with Python's JSON: NaN, 10**400 kept)."""
    path = root / json_name
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    return root


def _set(where: str, key: str, value):
    """An edit: ``data[key] = value`` (``where`` "top") or ``data["frames"][0][key] = value`` ("frame")."""
    def edit(data):
        (data if where == "top" else data["frames"][0])[key] = value
    return edit


@pytest.mark.parametrize("key, value, words", [
    ("file_path", "/", "names no possible image file"),  # was ValueError: PosixPath('/') has an empty name
    ("file_path", "a" * 300, "File name too long"),  # was OSError: [Errno 36] File name too long
    ("camera_angle_x", 0, "must be positive"),  # was ZeroDivisionError in focal_from_fov
    ("camera_angle_x", -0.5, "must be positive"),  # was a negative focal length, a mirrored camera
    ("camera_angle_x", math.pi, "must be below 3.14159"),  # was a focal length of ~0
    ("camera_angle_x", 10 ** 400, "must be a number"),  # was OverflowError: int too large to convert to float
    ("transform_matrix", [[10 ** 400] * 4] * 4, "4x4 matrix of numbers"),  # was OverflowError
    ("transform_matrix", [[1e39, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "non-finite"),  # was inf in c2w
    ("transform_matrix", np.zeros((4, 4)).tolist(), "singular rotation"),  # was accepted: NaN ray directions
], ids=["file_path /", "long file_path", "zero angle", "negative angle", "angle pi", "huge int angle",
        "huge int matrix", "matrix beyond float32", "singular matrix"])
def test_fuzz_found_blender(tmp_path, key, value, words):
    root = _edit(_blender(tmp_path, n=1), "transforms_train.json",
                 _set("top" if key == "camera_angle_x" else "frame", key, value))
    msg = _error(root)
    assert "transforms_train.json" in msg and words in msg, msg


@pytest.mark.parametrize("where, key, value, words", [
    ("top", "fl_x", 0, "'fl_x' must be positive"),  # was fx = 0: infinite ray directions
    ("frame", "fl_y", -11.0, "frame 0 'fl_y' must be positive"),  # was a mirrored camera
    ("top", "w", 0, "'w' must be positive"),  # was taken for "no w given"
    ("top", "h", -6, "'h' must be positive"),  # was a negative scale on fy and cy
    ("top", "camera_angle_y", 0, "'camera_angle_y' must be positive"),
    ("top", "aabb_scale", 10 ** 400, "'aabb_scale' must be a number"),  # was OverflowError
    ("top", "fl_x", 1e39, "intrinsics (fl_x fl_y cx cy, scaled to the images) beyond float32's range"),  # was inf
    ("frame", "k1", 1e39, "distortion k1 k2 p1 p2 beyond float32's range"),  # was inf
    ("top", "aabb_scale", 1e39, "scene box (1.5 * aabb_scale) beyond float32's range"),  # was an infinite box
    ("top", "fl_x", 1e-46, "is 0 in float32"),  # a positive float64 was fx = 0
], ids=["zero fl_x", "negative fl_y", "zero w", "negative h", "zero angle_y", "huge int aabb_scale",
        "fl_x beyond float32", "k1 beyond float32", "aabb_scale beyond float32", "fl_x below float32"])
def test_fuzz_found_instant_ngp(tmp_path, where, key, value, words):
    root = _edit(_ngp(tmp_path / "ngp", n=2), "transforms.json", _set(where, key, value))
    msg = _error(root, "all")
    assert "transforms.json" in msg and words in msg, msg


def test_fuzz_found_focal_rounded_to_zero_by_downscale(tmp_path):
    root = _edit(_ngp(tmp_path / "ngp", n=2), "transforms.json", _set("top", "fl_x", 1e-45))  # float32's least
    assert float(load_dataset(root, "all").cameras.fx[0]) > 0
    assert "is 0 in float32" in _error(root, "all", downscale=2)  # was fx = 0 after the downscale


def test_fuzz_found_line_breaks_in_file_names(tmp_path):
    """File names come from the JSON; a line break in one used to break the one-line message."""
    root = _blender(tmp_path, frames=[{"file_path": "./train/r\n0", "transform_matrix": _pose()}])
    msg = _error(root)  # the missing-images list
    assert "r\\n0.png" in msg and "missing" in msg
    (root / "train").mkdir(exist_ok=True)
    (root / "train" / "r\x1e0.png").write_bytes(b"not an image")
    _blender(root, frames=[{"file_path": "./train/r\x1e0.png", "transform_matrix": _pose()}])
    msg = _error(root)  # the decoder's message
    assert "r\\x1e0.png" in msg and "undecodable" in msg
