"""Training logs: a tqdm progress bar (loss, lr, speed), a CSV file and TensorBoard.

Only the main rank logs. On resume the CSV rows after the resumed step are
dropped and TensorBoard purges them, so a learning curve has no duplicates.
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

BASE_COLUMNS = ["global_step", "stage", "epoch", "iteration", "lr", "samples_per_s", "time_s"]


class CSVLog:
    """A CSV file whose columns grow when new scalar names appear (the file is rewritten then)."""

    def __init__(self, path, resume_step: int | None = None):
        self.path = Path(path)
        self.rows: list[dict] = []
        self.columns = list(BASE_COLUMNS)
        if self.path.is_file() and resume_step is not None:
            with open(self.path, newline="") as f:
                reader = csv.DictReader(f)
                for c in reader.fieldnames or []:
                    if c not in self.columns:
                        self.columns.append(c)
                self.rows = [r for r in reader if int(float(r["global_step"])) <= resume_step]
        self._rewrite()

    def _rewrite(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns)
            w.writeheader()
            w.writerows(self.rows)

    def write(self, row: dict) -> None:
        self.rows.append(row)
        new = [k for k in row if k not in self.columns]
        if new:
            self.columns += new
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow(row)


class TrainLogger:
    """Progress bar + CSV + TensorBoard for one training run.

    Args:
        work_dir: logs go to ``work_dir/log.csv`` and ``work_dir/tensorboard``.
        enabled: False on non-main ranks (everything becomes a no-op).
        resume_step: global step a resumed run continues after.
        tensorboard, progress: switch the two optional outputs.
    """

    def __init__(self, work_dir, enabled: bool = True, resume_step: int | None = None,
                 tensorboard: bool = True, progress: bool = True):
        self.enabled = enabled
        self.progress = progress
        self.bar = None
        self.tb = None
        self.csv = None
        self._t0 = time.perf_counter()
        if not enabled:
            return
        self.csv = CSVLog(Path(work_dir) / "log.csv", resume_step)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is an optional extra
                print("[sgetaichi] tensorboard is not installed: logging to CSV only "
                      "(pip install 'sgetaichi[tensorboard]')")
            else:
                kw = {"purge_step": resume_step + 1} if resume_step is not None else {}
                self.tb = SummaryWriter(str(Path(work_dir) / "tensorboard"), **kw)

    def start_stage(self, stage: str, total: int, done: int) -> None:
        if not (self.enabled and self.progress):
            return
        from tqdm import tqdm

        self.close_bar()
        self.bar = tqdm(total=total, initial=done, desc=f"train[{stage}]", dynamic_ncols=True,
                        unit="it", leave=True)

    def step(self, loss: float, lr: float, samples_per_s: float) -> None:
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}", sps=f"{samples_per_s:.2f}", refresh=False)
            self.bar.update(1)

    def log(self, global_step: int, stage: str, epoch: int, iteration: int, lr: float,
            samples_per_s: float, scalars: dict) -> None:
        if not self.enabled:
            return
        row = {"global_step": global_step, "stage": stage, "epoch": epoch, "iteration": iteration,
               "lr": lr, "samples_per_s": round(samples_per_s, 4),
               "time_s": round(time.perf_counter() - self._t0, 3), **scalars}
        self.csv.write(row)
        if self.tb is not None:
            self.tb.add_scalar("train/lr", lr, global_step)
            self.tb.add_scalar("train/samples_per_s", samples_per_s, global_step)
            for k, v in scalars.items():
                self.tb.add_scalar(f"train/{k}", v, global_step)

    def log_eval(self, global_step: int, results: dict) -> None:
        if self.tb is None:
            return
        for k, v in results.items():
            if isinstance(v, (int, float)):
                self.tb.add_scalar(f"val/{k}", v, global_step)

    def message(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def close(self) -> None:
        self.close_bar()
        if self.tb is not None:
            self.tb.close()
            self.tb = None
