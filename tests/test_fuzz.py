"""Fuzzing the input parsers with hypothesis: random and mutated inputs end in a valid result or in
the project's own error (a ``PPONeRFError`` whose message is one line naming the file), never in
another exception.

Covered: the Blender and instant-ngp transforms parsers through ``load_dataset`` (JSON structure,
matrices, intrinsics, distortion, file paths, images), the image decoder (random, truncated and
bit-flipped PNG and JPEG), the ``--c2w`` camera parser and the web bundle loader (mutated
manifest.json and weights.bin).

Example counts are bounded so that the file takes seconds in CI (``.ci/run``). Profiles, picked by
the environment variable ``HYPOTHESIS_PROFILE``:

- ``ci`` (the default): 50 examples per test, derandomized (every run tries the same examples, so
  CI never fails by chance), no example database;
- ``thorough``: 2000 examples per test, new random examples each run, failures kept in
  ``.hypothesis/`` and tried first next time::

      HYPOTHESIS_PROFILE=thorough python -m pytest -q tests/test_fuzz.py

A failure prints the minimal example; each bug found this way has a plain regression test beside
the module's other tests (tests/test_data.py, tests/test_web_export.py, tests/test_cli.py).
"""

import hashlib
import json
import math
import os
import re
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from hypothesis import event, given, settings
from hypothesis import strategies as st

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import read_image, write_png
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.render import parse_c2w
from ppo_nerf.web.bundle import check_bundle, load_bundle, read_manifest

# The examples are cheap (files of a few KiB, a model of 50 KiB), but the first one of a test carries
# one-off costs (the first model, the hash grid's C++ extension): no deadline.
settings.register_profile("ci", max_examples=50, deadline=None, derandomize=True, database=None,
                          print_blob=True)
settings.register_profile("thorough", max_examples=2000, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

SIZE = (8, 6)  # (w, h) of every generated image


# ----------------------------------------------------------------------------- the contract


def own_error(call, *names: str):
    """``call()``'s result, or None where it raised the project's own error: one line naming one of
    ``names`` (the file, folder or flag at fault). Any other exception propagates and fails the example."""
    try:
        out = call()
    except PPONeRFError as e:
        msg = str(e)
        assert msg and len(msg.splitlines()) == 1, f"not one line: {msg!r}"
        assert any(n in msg for n in names), f"none of {names} named in {msg!r}"
        event(f"{type(e).__name__}: {_gist(msg, names)}")  # pytest --hypothesis-show-statistics
        return None
    event("valid")
    return out


def _gist(msg: str, names) -> str:
    """The kind of problem a message states, without its paths and numbers (for the statistics)."""
    for n in names:
        msg = msg.replace(n, "")
    return re.sub(r"'[^']*'|\d+(\.\d+)?(e[+-]?\d+)?", "_", msg.split(": ", 1)[-1])[:70]


# ----------------------------------------------------------------------------- values


# Numbers a parser must survive: zero and signs, float32 and float64 limits, integers JSON keeps
# exact but float() cannot convert, NaN and infinities (json.dumps writes NaN / Infinity), bools.
EDGE_NUMBERS = [0, -1, 1, 0.0, -0.0, 0.5, 1e-45, 1e-320, 3.4e38, 1e39, 1e308, -1e308, 2 ** 31, 2 ** 63,
                10 ** 30, 10 ** 400, -10 ** 400, math.pi, 2 * math.pi, -math.pi, math.nan, math.inf,
                -math.inf, True, False]
numbers = st.one_of(st.sampled_from(EDGE_NUMBERS), st.floats(), st.integers())
json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)


def _eye(scale=1.0, t=(0.0, 0.0, 4.0)):
    m = np.eye(4) * scale
    m[3, 3] = 1.0
    m[:3, 3] = t
    return m.tolist()


SINGULAR = [np.zeros((4, 4)).tolist(), _eye(0.0), [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]],
            [[1, 2, 3, 0], [2, 4, 6, 0], [1, 1, 1, 4], [0, 0, 0, 1]], _eye(1e-30), _eye(1e30)]
matrices = st.one_of(
    st.lists(st.lists(st.floats(-10, 10), min_size=4, max_size=4), min_size=4, max_size=4),  # finite, any
    st.lists(st.lists(numbers, min_size=4, max_size=4), min_size=4, max_size=4),  # NaN, inf, huge
    st.lists(st.lists(numbers, max_size=5), max_size=5),  # any shape, ragged
    st.sampled_from(SINGULAR),
    st.lists(numbers, min_size=16, max_size=16),  # flat
    json_values,
)
# file_path values: odd, absolute, traversing, long, with a line break or a NUL, not strings
OUTSIDE = ("/etc/passwd", "/dev/null")  # absolute file_paths: the error names them, not the dataset
file_paths = st.one_of(
    st.sampled_from(["", ".", "..", "/", "./", "./train/", "train//r_0", "../../../../../../etc/passwd", *OUTSIDE,
                     "a" * 300, "a/" * 3000, "r\n0", "r\x000", "\u00fc\u00f1/\u2028x",
                     "C:\\images\\r_0.png", "./train/r_0.PNG", "./train/r_0.png/"]),
    st.text(max_size=30),
    json_values,
)
# intrinsics and distortion values, per key
INTRINSIC_KEYS = ["fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                  "k1", "k2", "p1", "p2", "aabb_scale"]
key_values = st.one_of(numbers, st.floats(-1e3, 1e3), json_values, st.lists(numbers, max_size=4),
                       st.sampled_from(["1.5", "nan", "-inf", "", "1e999"]))
# names of image files on disk (created for real, so the error messages carry them)
file_names = st.text(st.characters(exclude_characters="/\x00", exclude_categories=("Cs",)), min_size=1,
                     max_size=40).filter(lambda s: s not in (".", "..") and len(s.encode()) < 200)


# ----------------------------------------------------------------------------- JSON mutation


def _paths(obj, prefix=()):
    """Every place in a JSON tree, as a tuple of keys / indices (the root is ())."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


@st.composite
def mutated(draw, base, values=json_values, max_mutations=3):
    """``base`` (a JSON object, not modified) with 0..``max_mutations`` random edits: a value replaced
    (by ``values``, a number or another type), a key or list element deleted, a list grown."""
    obj = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(0, max_mutations))):
        paths = list(_paths(obj))[1:]  # not the root: a file that is no JSON object is another test's
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "number", "retype", "delete", "grow"]))
        parent, key = _get(obj, path[:-1]), path[-1]
        old = parent[key]
        if op == "replace":
            parent[key] = draw(values)
        elif op == "number":
            parent[key] = draw(numbers)
        elif op == "retype":
            parent[key] = draw(st.sampled_from([str(old), [old], {"value": old}, None, json.dumps(old)]))
        elif op == "delete":
            del parent[key]
        elif isinstance(old, list):
            old.append(draw(values) if not old or draw(st.booleans()) else old[-1])
    return obj


# ----------------------------------------------------------------------------- images


def _encoded(write) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a"
        write(p)
        return p.read_bytes()


rng0 = np.random.default_rng(0)
IMAGES = {
    "png8": _encoded(lambda p: iio.imwrite(p, rng0.integers(0, 256, (SIZE[1], SIZE[0], 4), dtype=np.uint8),
                                           extension=".png")),
    "png16": _encoded(lambda p: write_png(p, rng0.integers(0, 65536, (SIZE[1], SIZE[0], 3), dtype=np.uint16))),
    "grey": _encoded(lambda p: write_png(p, rng0.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8))),
    "jpeg": _encoded(lambda p: iio.imwrite(p, rng0.integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8),
                                           extension=".jpg", quality=90)),
}


@st.composite
def image_bytes(draw):
    """A valid small PNG (8- or 16-bit) or JPEG, or one truncated, bit-flipped, spliced, or random bytes."""
    data = bytearray(IMAGES[draw(st.sampled_from(sorted(IMAGES)))])
    op = draw(st.sampled_from(["keep", "truncate", "flip", "flip", "overwrite", "random"]))
    if op == "truncate":
        del data[draw(st.integers(0, len(data) - 1)):]
    elif op == "flip":  # a few bits anywhere, header included
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif op == "overwrite":  # a run of bytes, e.g. a chunk length or the image size
        i = draw(st.integers(0, len(data) - 1))
        data[i:i + 4] = draw(st.binary(min_size=1, max_size=4))
    elif op == "random":
        data = bytearray(draw(st.binary(max_size=200)))
    return bytes(data)


# ----------------------------------------------------------------------------- datasets


def _check_dataset(root: Path, split: str, downscale: int) -> None:
    ds = own_error(lambda: load_dataset(root, split, downscale), str(root), *OUTSIDE)
    if ds is None:
        return
    cams = ds.cameras
    n = len(ds)
    images = list(ds.images) if isinstance(ds.images, list) else [ds.images]  # a list: frames of several sizes
    if isinstance(ds.images, list):
        assert [tuple(im.shape) for im in images] == [(int(h), int(w), 4) for w, h in zip(cams.widths, cams.heights)]
    assert n >= 1 and (isinstance(ds.images, list) or ds.images.shape == (n, cams.height, cams.width, 4))
    for im in images:
        assert torch.isfinite(im).all() and 0 <= float(im.min()) and float(im.max()) <= 1
    assert cams.c2w.shape == (n, 4, 4) and torch.isfinite(cams.c2w).all()
    for t in (cams.fx, cams.fy, cams.cx, cams.cy):
        assert t.shape == (n,) and torch.isfinite(t).all()
    assert (cams.fx > 0).all() and (cams.fy > 0).all(), (cams.fx, cams.fy)
    assert cams.distortion is None or torch.isfinite(cams.distortion).all()
    assert (torch.linalg.matrix_rank(cams.c2w[:, :3, :3].double()) == 3).all(), cams.c2w


@st.composite
def frame_images(draw, n):
    """``n`` (file name, bytes) pairs, mostly valid images, names odd in some examples."""
    odd = draw(st.booleans())
    names = [draw(file_names) if odd else f"r_{i}.png" for i in range(n)]
    valid = draw(st.booleans())
    return [(name, IMAGES["png8"] if valid else draw(image_bytes())) for name in names]


def _write(root: Path, json_name: str, data, images) -> None:
    for name, blob in images:
        try:
            (root / name).write_bytes(blob)
        except OSError:  # the file system refuses the name: not the loader's business
            pass
    (root / json_name).write_text(json.dumps(data), encoding="utf-8")


@given(st.data(), st.integers(1, 3), st.sampled_from(["train", "test"]), st.sampled_from([1, 1, 2, 3]))
def test_fuzz_blender(data, n, split, downscale):
    images = data.draw(frame_images(n))
    frames = [{"file_path": name, "transform_matrix": _eye(t=(i, 0, 4))} for i, (name, _) in enumerate(images)]
    base = {"camera_angle_x": 0.69, "frames": frames}
    doc = data.draw(mutated(base))
    if data.draw(st.booleans()):  # a targeted edit of a known key
        frames = doc.get("frames")
        target = data.draw(st.sampled_from(frames)) if isinstance(frames, list) and frames else None
        if isinstance(target, dict):
            target[data.draw(st.sampled_from(["transform_matrix", "file_path"]))] = data.draw(
                matrices if data.draw(st.booleans()) else file_paths)
        else:
            doc["camera_angle_x"] = data.draw(key_values)
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        _write(root, f"transforms_{split}.json", doc, images)
        _check_dataset(root, split, downscale)


@given(st.data(), st.integers(1, 10), st.sampled_from(["train", "test", "all"]), st.sampled_from([1, 1, 2]))
def test_fuzz_instant_ngp(data, n, split, downscale):
    images = data.draw(frame_images(n))
    frames = [{"file_path": name, "transform_matrix": _eye(t=(i, 0, 4))} for i, (name, _) in enumerate(images)]
    base = {"fl_x": 10.0, "fl_y": 11.0, "cx": 4.0, "cy": 3.0, "w": SIZE[0], "h": SIZE[1],
            "k1": -0.1, "k2": 0.01, "p1": 0.0, "p2": 0.0, "aabb_scale": 2, "frames": frames}
    doc = data.draw(mutated(base))
    for _ in range(data.draw(st.integers(0, 3))):  # targeted edits of intrinsics, top level or per frame
        frames = doc.get("frames")
        where = doc
        if isinstance(frames, list) and frames and data.draw(st.booleans()):
            where = data.draw(st.sampled_from(frames))
        if isinstance(where, dict):
            key = data.draw(st.sampled_from(INTRINSIC_KEYS + ["transform_matrix", "file_path"]))
            where[key] = data.draw(matrices if key == "transform_matrix" else
                                   file_paths if key == "file_path" else key_values)
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        _write(root, "transforms.json", doc, images)
        _check_dataset(root, split, downscale)


@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_fuzz_transforms_bytes(blob):
    """Not JSON at all, or not UTF-8."""
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "transforms.json").write_bytes(blob)
        _check_dataset(Path(d), "all", 1)


@given(image_bytes(), file_names)
def test_fuzz_image_decoder(blob, name):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(blob)
        img = own_error(lambda: read_image(path), str(Path(d)))
        if img is not None:
            assert img.dtype == np.float32 and img.ndim == 3 and img.shape[2] == 4
            assert np.isfinite(img).all() and img.min() >= 0 and img.max() <= 1


# ----------------------------------------------------------------------------- --c2w


def _c2w_text(values, sep):
    return sep.join(repr(v) if isinstance(v, float) else str(v) for v in values)


c2w_texts = st.one_of(
    st.text(),
    st.builds(_c2w_text, st.lists(numbers, min_size=14, max_size=18), st.sampled_from([" ", ",", ", ", "\t", ",,"])),
    st.builds(_c2w_text, st.lists(st.floats(-1e3, 1e3), min_size=16, max_size=16), st.sampled_from([" ", ","])),
    st.lists(st.sampled_from(["1", "0", "-0", "1e39", "-1e39", "nan", "inf", "1_0", "0x1", "\u0661", ",", " ",
                              "\n", "1e-50", "+", "--1", "\u00a0"]), max_size=40).map("".join),
)


@given(c2w_texts)
def test_fuzz_c2w(text):
    m = own_error(lambda: parse_c2w(text), "--c2w")
    if m is not None:
        assert m.shape == (4, 4) and m.dtype == torch.float32 and torch.isfinite(m).all()


# ----------------------------------------------------------------------------- bundles


@pytest.fixture(scope="module")
def small_bundle():
    """A ppo-nerf bundle of an untrained model (every section and tensor kind, 50 KiB of weights)."""
    from ppo_nerf.configs import preset
    from ppo_nerf.pipeline import build_model
    from ppo_nerf.web.export import export_model

    cfg = preset("ppo-nerf")
    cfg.model.ngp.grid.n_levels = 4
    cfg.model.ngp.grid.log2_hashmap_size = 10
    cfg.model.sampler.ppo.occupancy.resolution = 8
    cfg.model.sampler.ppo.hidden_dim = 16
    aabb = torch.tensor([[-1.5] * 3, [1.5] * 3])
    info = {"aabb": aabb.tolist(), "first_c2w": _eye(), "width": 8, "height": 6, "fov_x": 0.69, "focal": 11.5,
            "camera_distance": 4.0}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bundle"
        export_model(build_model(cfg, aabb), info, cfg.background, out, 0, {"run": "fuzz"})
        yield {"manifest": json.loads((out / "manifest.json").read_text()),
               "weights": (out / "weights.bin").read_bytes()}


# Edits of weights.bin, drawn as small tuples (a failure then prints the edit, not 50 KB of bytes).
weights_edits = st.one_of(
    st.just(("keep",)),
    st.tuples(st.just("truncate"), st.integers(0, 2 ** 16)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 2 ** 16), st.integers(0, 7)), min_size=1,
                                        max_size=8)),
    st.tuples(st.just("grow"), st.binary(min_size=1, max_size=64)),
    st.just(("empty",)),
)


def _edit_weights(blob: bytes, edit: tuple) -> bytes:
    data = bytearray(blob)
    if edit[0] == "truncate":
        del data[edit[1] % len(data):]
    elif edit[0] == "flip":
        for i, bit in edit[1]:
            data[i % len(data)] ^= 1 << bit
    elif edit[0] == "grow":
        data += edit[1]
    elif edit[0] == "empty":
        data = bytearray()
    return bytes(data)


@pytest.mark.filterwarnings("ignore:Initializing zero-element tensors")  # a size mutated to 0
@given(st.data())
def test_fuzz_bundle(small_bundle, data):
    manifest = data.draw(mutated(small_bundle["manifest"], max_mutations=2))
    # and the numbers the model is built from: sizes, counts, offsets (most of the manifest is prose)
    sizes = [p for p in _paths(manifest) if p and p[0] in ("field", "sampler", "tensors", "weights")
             and isinstance(_get(manifest, p), (int, float))]
    for _ in range(data.draw(st.integers(0, 3)) if sizes else 0):
        path = data.draw(st.sampled_from(sizes))
        _get(manifest, path[:-1])[path[-1]] = data.draw(st.integers(-2, 64) | numbers)
    weights = _edit_weights(small_bundle["weights"], data.draw(weights_edits))
    with tempfile.TemporaryDirectory() as d:
        b = Path(d) / "b"
        b.mkdir()
        for name in ("index.html", "main.js"):
            (b / name).write_text("")
        (b / "weights.bin").write_bytes(weights)
        w = manifest.get("weights")
        if isinstance(w, dict) and data.draw(st.booleans()):  # a manifest that agrees with the blob
            w["bytes"] = len(weights)
            w["sha256"] = hashlib.sha256(weights).hexdigest()
        (b / "manifest.json").write_text(json.dumps(manifest))
        where = str(b)
        own_error(lambda: read_manifest(b), where)
        own_error(lambda: check_bundle(b), where)
        mode = data.draw(st.sampled_from([None, "ppo", "occupancy", "uniform", "nerf"]))
        verify = data.draw(st.booleans())
        out = own_error(lambda: load_bundle(b, mode, verify=verify), where)
        if out is not None:
            m, model = out
            assert isinstance(m, dict) and not model.training
