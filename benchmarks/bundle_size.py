"""Size and image quality of the web bundle's precisions: bytes raw and gzipped, per part, and test-split
PSNR of the float32 run and of its q8 and f16 bundles rendered in PyTorch (``web.bundle.load_bundle``).

    python benchmarks/bundle_size.py --run RUN [--views 10] [--variants] [--output docs/results/bundle_lego_t19.json]

Exports RUN with ``--precision q8`` and ``--precision f16`` into a temporary folder, then reports

- sizes: the bundle's files, weights.bin raw and after gzip -6 (what a static host that compresses sends),
  each file gzipped on its own (the whole download), and per part (hash table with its scales, field MLPs,
  policy, occupancy bitfield, occupancy opacities), each part's tensors gzipped together;
- PSNR over the first --views test views on the run's background, per view and mean, with samples per
  ray: the run's float32 model rendered as ``ppo-nerf eval`` renders it, and each bundle in its own sampler;
- with --variants, other schemes on the f16 bundle's model: the hash table with per-block scales (256,
  1024, 4096 rows) or per-level scales at 8, 7, 6, 5 bits, and int8 field MLPs or policy (one scale per
  output row), each with its gzipped bytes and PSNR.

Prints a markdown table and writes JSON.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ppo_nerf.bench.machine import git_commit, machine_info
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web import quantize as Q
from ppo_nerf.web.bundle import load_bundle, read_manifest
from ppo_nerf.web.export import PARTS, export_run, tensor_part

MIB = 2 ** 20


def gz(data: bytes) -> int:
    return len(gzip.compress(data, 6))


def bundle_sizes(bundle: Path) -> dict:
    """Raw and gzipped bytes: files, weights.bin, and per part of weights.bin."""
    m = read_manifest(bundle)
    blob = (bundle / "weights.bin").read_bytes()
    files = {p.name: p.read_bytes() for p in sorted(bundle.iterdir()) if p.is_file()}
    groups: dict[str, list] = {}
    for name, t in sorted(m["tensors"].items(), key=lambda kv: kv[1]["offset"]):
        part = "occupancy_bits" if name == "grid.occupied" else "occupancy_alpha" if name == "grid.alpha" \
            else tensor_part(name)
        groups.setdefault(part, []).append(blob[t["offset"]:t["offset"] + t["nbytes"]])
    parts = {k: {"bytes": sum(map(len, v)), "gzip_bytes": gz(b"".join(v))} for k, v in groups.items()}
    return {"total_bytes": sum(map(len, files.values())), "total_gzip_bytes": sum(gz(d) for d in files.values()),
            "weights_bytes": len(blob), "weights_gzip_bytes": gz(blob), "parts": parts}


def split_psnr(model, dataset, targets, background, views: int, chunk: int) -> dict:
    per = []
    with torch.no_grad():
        for i in range(views):
            out = render_view(model, dataset.cameras, i, model.space, background, chunk=chunk)
            per.append({"name": dataset.names[i], "psnr": float(psnr(out["rgb"], targets[i])),
                        "samples_per_ray": float(out["samples_per_ray"].float().mean())})
    return {"psnr": float(np.mean([p["psnr"] for p in per])),
            "samples_per_ray": float(np.mean([p["samples_per_ray"] for p in per])), "per_view": per}


def q8_linears(seqs) -> int:
    """Replaces every Linear's weight by its int8 decode (one scale per output row); gzipped bytes saved."""
    saved = 0
    for seq in seqs:
        for lin in (m for m in seq if isinstance(m, torch.nn.Linear)):
            w = lin.weight.detach().numpy().astype(np.float32)
            s = Q.block_scales(w, 1)
            q = Q.quantize(w, s, 1)
            saved += gz(w.astype(np.float16).tobytes()) - gz(q.tobytes() + s.tobytes())
            lin.weight.data.copy_(torch.from_numpy(Q.dequantize(q, s, 1).astype(np.float32)))
    return saved


def variants(f16_bundle: Path, table: np.ndarray, layout, evaluate) -> list:
    out = []
    _, model = load_bundle(f16_bundle)
    params = model.field.encoding.params
    f16_gz = gz(table.astype(np.float16).tobytes())
    schemes = [(f"per-block {b} rows, 8 bit", b, 8, Q.block_scales(table, b)) for b in (256, 1024, 4096)]
    schemes += [(f"per-level, {bits} bit", 1024, bits, Q.level_scales(table, layout.offsets, layout.sizes, 1024, bits))
                for bits in (8, 7, 6, 5)]
    for label, rows, bits, scales in schemes:
        q = Q.quantize(table, scales, rows, bits)
        params.data.copy_(torch.from_numpy(Q.dequantize(q, scales, rows).astype(np.float32)))
        size = gz(q.tobytes()) + gz(scales.tobytes())
        r = evaluate(model)
        out.append({"variant": f"hash table {label}", "hash_table_gzip_bytes": size, "gzip_saved_bytes": f16_gz - size,
                    "zero_fraction": float((q == 0).mean()), "psnr": r["psnr"], "samples_per_ray": r["samples_per_ray"]})
        print(f"  {out[-1]['variant']}: {size / MIB:.2f} MiB gzipped, {r['psnr']:.3f} dB", flush=True)
    for part, seqs in (("field MLPs", lambda m: [m.field.density_mlp, m.field.color_mlp]),
                       ("policy", lambda m: [m.agent.actor])):
        _, model = load_bundle(f16_bundle)
        saved = q8_linears(seqs(model))
        r = evaluate(model)
        out.append({"variant": f"{part} int8 (per output row), hash table f16", "gzip_saved_bytes": saved,
                    "psnr": r["psnr"], "samples_per_ray": r["samples_per_ray"]})
        print(f"  {out[-1]['variant']}: {saved / 1024:.1f} KiB gzipped saved, {r['psnr']:.3f} dB", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--views", type=int, default=10, help="test views (the first N of the split)")
    ap.add_argument("--variants", action="store_true", help="also measure the other quantization schemes")
    ap.add_argument("--output", type=Path, default=None, help="JSON to write")
    args = ap.parse_args(argv)

    cfg, model, step, ckpt = load_run(args.run, torch.device("cpu"))
    dataset = load_dataset(cfg.data, "test", cfg.downscale)
    views = min(args.views, len(dataset))
    background = torch.tensor(cfg.background, dtype=torch.float32)
    targets = dataset.rgb(background)

    def evaluate(m):
        return split_psnr(m, dataset, targets, background, views, cfg.train.render_chunk)

    report = {"command": " ".join(["python", Path(sys.argv[0]).as_posix()] + list(argv if argv is not None else sys.argv[1:])),
              "machine": machine_info(), "git": git_commit(), "run": {"method": cfg.method, "checkpoint": ckpt.name,
              "step": step, "log2_hashmap_size": cfg.model.ngp.grid.log2_hashmap_size, "downscale": cfg.downscale},
              "views": views, "views_in_split": len(dataset), "float32": evaluate(model), "bundles": {}}
    print(f"float32 run: {report['float32']['psnr']:.3f} dB over {views} test views", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for precision in ("q8", "f16"):
            bundle = Path(tmp) / precision
            t = time.perf_counter()
            export_run(args.run, bundle, precision=precision)
            entry = {"export_seconds": time.perf_counter() - t, **bundle_sizes(bundle)}
            m, bm = load_bundle(bundle)
            entry.update(sampler=m["sampler"]["kind"], **evaluate(bm))
            entry["psnr_minus_float32"] = entry["psnr"] - report["float32"]["psnr"]
            report["bundles"][precision] = entry
            print(f"{precision}: {entry['total_gzip_bytes'] / MIB:.2f} MiB gzipped, {entry['psnr']:.3f} dB "
                  f"({entry['psnr_minus_float32']:+.3f})", flush=True)
        if args.variants:
            table = model.field.encoding.params.detach().numpy().astype(np.float32)
            report["variants"] = variants(Path(tmp) / "f16", table, model.field.encoding.layout, evaluate)

    b = report["bundles"]
    print(f"\n{cfg.method}, step {step}, T=2^{cfg.model.ngp.grid.log2_hashmap_size}, {views} test views\n")
    print("| | float32 run | " + " | ".join(b) + " |")
    print("|---|---|" + "---|" * len(b))
    print("| bundle MiB (gzipped) | | " + " | ".join(f"{e['total_bytes'] / MIB:.2f} ({e['total_gzip_bytes'] / MIB:.2f})"
                                               for e in b.values()) + " |")
    for part in PARTS[:-1] + ("occupancy_bits", "occupancy_alpha"):
        cells = [f"{e['parts'][part]['bytes'] / MIB:.3f} ({e['parts'][part]['gzip_bytes'] / MIB:.3f})"
                 if part in e["parts"] else "-" for e in b.values()]
        print(f"| {part} MiB (gzipped) | | " + " | ".join(cells) + " |")
    print(f"| test PSNR dB | {report['float32']['psnr']:.3f} | " + " | ".join(
        f"{e['psnr']:.3f} ({e['psnr_minus_float32']:+.3f})" for e in b.values()) + " |")
    print(f"| samples/ray | {report['float32']['samples_per_ray']:.2f} | " + " | ".join(
        f"{e['samples_per_ray']:.2f}" for e in b.values()) + " |")
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
