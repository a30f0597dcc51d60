"""One rank of a data-parallel test run, started by torchrun from tests/test_distributed.py:

    torchrun --standalone --nproc_per_node 2 tests/distributed_worker.py SPEC.json

SPEC: {"preset", "scene", "run", "steps", "out", "resume", "overrides"}. Each rank trains through the
public ``train`` (the model is caught as it is built), then writes what the test compares to OUT:
rank{r}.pt (its model's state dict) and rank{r}_writes.json (every file it opened for writing or
renamed into inside the run folder).
"""

import builtins
import json
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import shrink_config  # noqa: E402

from ppo_nerf.engine import trainer  # noqa: E402
from ppo_nerf.pipeline import load_config  # noqa: E402


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    rank = int(os.environ["RANK"])
    run, out = Path(spec["run"]).resolve(), Path(spec["out"])
    if spec.get("resume"):
        cfg = load_config(run)
        cfg.train.max_steps = spec["steps"]
    else:
        cfg = shrink_config(spec["preset"], Path(spec["scene"]), spec["steps"], **spec.get("overrides", {}))

    built = []
    build = trainer.build_model
    trainer.build_model = lambda *a, **k: built.append(build(*a, **k)) or built[-1]

    writes = []
    real_open, real_replace = builtins.open, os.replace

    def inside(path) -> bool:
        try:
            return Path(path).resolve().is_relative_to(run)
        except (TypeError, ValueError):
            return False

    def open_(file, mode="r", *a, **k):
        if any(c in mode for c in "wax+") and inside(file):
            writes.append(str(file))
        return real_open(file, mode, *a, **k)

    def replace_(src, dst, *a, **k):
        if inside(dst):
            writes.append(str(dst))
        return real_replace(src, dst, *a, **k)

    builtins.open, os.replace = open_, replace_
    try:
        summary = trainer.train(cfg, run, quiet=True, resume=bool(spec.get("resume")))
    finally:
        builtins.open, os.replace = real_open, real_replace
    torch.save(built[0].state_dict(), out / f"rank{rank}.pt")
    (out / f"rank{rank}_writes.json").write_text(json.dumps({"writes": writes, "summary": summary}))


if __name__ == "__main__":
    main()
