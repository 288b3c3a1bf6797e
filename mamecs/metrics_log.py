"""Run logs: ``metrics.csv`` always (what the plots and notebooks read), wandb when chosen."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any


class MetricsLog:
    """Appends one row per logging step to ``run_dir/metrics.csv``, with a fixed header.

    The columns are declared up front so every row has the same ones; a value missing from
    a row is written empty, and a key that is not a column is an error (it would otherwise
    be silently lost). Rows already in the file are kept when a run resumes.
    """

    def __init__(
        self,
        run_dir: str | Path,
        columns: list[str],
        wandb_run: Any | None = None,
    ) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        self.columns = list(columns)
        self.wandb_run = wandb_run
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                header = next(csv.reader(f), [])
            if header != self.columns:
                raise ValueError(
                    f"{self.path} has columns {header}, this run logs {self.columns}: "
                    "resume with the same version and config, or use a new run directory"
                )
        else:
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self.columns)

    def log(self, row: dict[str, Any]) -> None:
        unknown = sorted(set(row) - set(self.columns))
        if unknown:
            raise KeyError(f"metrics {unknown} are not columns of {self.path.name}")
        values = [_plain(row.get(c)) for c in self.columns]
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow(values)
        if self.wandb_run is not None:
            self.wandb_run.log(
                {k: v for k, v in row.items() if v is not None}, step=row.get("frames")
            )

    def close(self) -> None:
        if self.wandb_run is not None:
            self.wandb_run.finish()


def _plain(value: Any) -> Any:
    if value is None:
        return ""
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def read_metrics(path: str | Path) -> list[dict[str, float | None]]:
    """The rows of a ``metrics.csv``, numbers as floats and empty cells as None."""
    with Path(path).open(newline="") as f:
        return [
            {k: (float(v) if v not in ("", None) else None) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]
