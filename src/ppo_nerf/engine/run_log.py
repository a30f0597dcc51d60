"""What a run writes while it trains: ``train_log.jsonl`` (one JSON object a line, read back by
``ppo-nerf bench`` while the run is going) and TensorBoard scalars (``tensorboard --logdir RUN``)."""

from __future__ import annotations

import json
from pathlib import Path


class RunLog:
    """The run's JSONL log and TensorBoard writer, written only through here."""

    def __init__(self, run_dir: Path):
        from torch.utils.tensorboard import SummaryWriter  # imported late: it is slow to import

        self.writer = SummaryWriter(str(run_dir))
        self.file = open(Path(run_dir) / "train_log.jsonl", "a")

    def line(self, record: dict) -> None:
        """One JSONL line, flushed at once so a reader polling the file sees it."""
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()

    def scalars(self, record: dict, step: int, prefix: str = "train") -> None:
        """Every value but the step as a TensorBoard scalar; names without a namespace go under ``prefix/``."""
        for k, v in record.items():
            if k != "step":
                self.writer.add_scalar(k if "/" in k else f"{prefix}/{k}", v, step)

    def close(self) -> None:
        self.writer.close()
        self.file.close()


class NullLog:
    """What ranks other than 0 log to under data-parallel training: nothing (rank 0 writes the run)."""

    def line(self, record: dict) -> None:
        pass

    def scalars(self, record: dict, step: int, prefix: str = "train") -> None:
        pass

    def close(self) -> None:
        pass
