"""Training logs: a CSV file always, TensorBoard when it is installed.

The loop keeps the log as a list of row dicts (stored in every checkpoint); :class:`TrainingLogger`
mirrors it to ``log.csv``. On resume the CSV is rewritten from the checkpoint's rows, so it never
holds rows from steps that the resumed run replays.
"""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["TrainingLogger"]


class TrainingLogger:
    """Mirror of the training log rows to ``<output_dir>/log.csv`` (+ TensorBoard if available).

    Each row has ``epoch``, ``step`` (global step), ``split`` (``"train"`` or ``"val"``) and any
    number of float columns (``loss``, ``learning_rate``, validation metrics, ...). The header is
    the union of the columns seen so far; when a new column appears the file is rewritten.

    Args:
        output_dir: folder of ``log.csv`` (and ``tensorboard/``).
        rows: rows already logged (from a checkpoint); written at once.
        tensorboard: write TensorBoard event files too, if ``torch.utils.tensorboard`` imports.
        enabled: False on non-zero DDP ranks, which log nothing.
    """

    def __init__(
        self,
        output_dir: str | os.PathLike[str],
        *,
        rows: list[dict[str, Any]] | None = None,
        tensorboard: bool = True,
        enabled: bool = True,
    ) -> None:
        self.path = Path(output_dir) / "log.csv"
        self.enabled = enabled
        self.rows: list[dict[str, Any]] = list(rows or [])
        self._columns: list[str] = []
        self._writer = None
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rewrite()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional, not a dependency
                SummaryWriter = None
            if SummaryWriter is not None:
                self._writer = SummaryWriter(log_dir=str(self.path.parent / "tensorboard"))

    def log(self, row: dict[str, Any]) -> None:
        """Append one row (kept in :attr:`rows`, written to the CSV and TensorBoard)."""
        self.rows.append(dict(row))
        if not self.enabled:
            return
        if any(key not in self._columns for key in row):
            self._rewrite()
        else:
            with self.path.open("a", newline="") as stream:
                csv.DictWriter(stream, fieldnames=self._columns).writerow(row)
        if self._writer is not None:
            split = row.get("split", "train")
            for key, value in row.items():
                if key not in ("epoch", "step", "split") and isinstance(value, int | float):
                    self._writer.add_scalar(f"{split}/{key}", value, global_step=row["step"])

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _rewrite(self) -> None:
        columns: list[str] = ["epoch", "step", "split"]
        for row in self.rows:
            columns.extend(key for key in row if key not in columns)
        self._columns = columns
        handle, temporary = tempfile.mkstemp(prefix=".log.", suffix=".csv", dir=self.path.parent)
        with os.fdopen(handle, "w", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=columns)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(temporary, self.path)
