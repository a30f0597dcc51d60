"""Do two `ppo-nerf eval` JSONs of one run agree: the same PSNR within ``--tol`` dB?

The GPU and the CPU render one checkpoint with different kernels (TF32 matmuls, CUDA's autocast
against the CPU's bf16 path, other summation orders), so their images differ in the last bits;
their PSNRs must not differ by more than a rounding's worth. Used by benchmarks/gpu_smoke.sh:

    python benchmarks/eval_parity.py EVAL_CUDA.json EVAL_CPU.json --tol 0.1 [--output parity.json]

Exit 0 when they agree, 1 (one line saying by how much) when not, 2 when a file is unreadable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def psnr_of(path: Path) -> tuple[float, dict]:
    """The mean PSNR of an eval JSON and what it was measured on (one line on stderr and exit 2 if unreadable)."""
    try:
        data = json.loads(Path(path).read_text())
        return float(data["results"]["psnr"]), {k: data.get(k) for k in ("device", "step", "split", "checkpoint")}
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"eval_parity: {path}: not an eval JSON ({type(e).__name__}: {e})", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="eval JSON (e.g. on CUDA)")
    ap.add_argument("b", type=Path, help="eval JSON of the same run (e.g. on the CPU)")
    ap.add_argument("--tol", type=float, default=0.1, help="largest PSNR difference allowed, dB")
    ap.add_argument("--output", type=Path, default=None, help="JSON with both PSNRs and the verdict")
    args = ap.parse_args(argv)
    (pa, ma), (pb, mb) = psnr_of(args.a), psnr_of(args.b)
    diff = abs(pa - pb)
    ok = diff <= args.tol
    if args.output is not None:
        args.output.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "psnr_a": pa, "psnr_b": pb,
                                           "diff_db": diff, "tol_db": args.tol, "ok": ok, "meta_a": ma,
                                           "meta_b": mb}, indent=1) + "\n")
    if not ok:
        print(f"eval_parity: PSNR {pa:.3f} dB ({ma.get('device')}) vs {pb:.3f} dB ({mb.get('device')}): "
              f"{diff:.3f} dB apart, more than {args.tol} dB", file=sys.stderr)
        return 1
    print(f"eval_parity: PSNR {pa:.3f} vs {pb:.3f} dB, {diff:.3f} dB apart (tolerance {args.tol} dB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
