"""The training run's log: rank 0's JSON-lines records (OUT/log.jsonl) and progress bar, and the one
line per object that summarises a validation pass.

A module of its own so that ``export.train`` holds the run (data, model, loss, loop) and stays a file
one can read through; both stand on ``export.train_config`` (the config and the run's place).
"""

from __future__ import annotations

import json
import time

from export.curve import detected_percent
from export.train_config import Run, TrainConfig
from flightpose.measure.metrics import DEPTH_BIN_NAMES


def format_eval(result: dict) -> str:
    lines = []
    for name, table in result.items():
        row = table.get("add_0.1d", {})
        cells = " ".join(
            f"{k} {'-' if row.get(k) is None else f'{row[k]:.1f}'}" for k in (*DEPTH_BIN_NAMES, "all")
        )
        line = f"{name} ADD-0.1d {cells}  (detected {detected_percent(table):.1f} %)"
        if "corner_error_px" in table:  # best cell's corners vs the collapsed (all-at-centre) prediction
            pairs = " ".join(
                f"{k} {table['corner_error_px'][k]:.1f}/{table['collapsed_error_px'][k]:.1f}"
                for k in (*DEPTH_BIN_NAMES, "all")
                if table["corner_error_px"].get(k) is not None
            )
            line += f"; corner error / collapsed px: {pairs}"
        lines.append(line)
    return "\n".join(lines)


class TrainLog:
    """Rank 0's JSON-lines log (OUT/log.jsonl) and progress bar; silent on the other ranks."""

    def __init__(self, run: Run, cfg: TrainConfig, start: int):
        self.cfg, self.master = cfg, run.master
        self.file = (run.out / "log.jsonl").open("a") if run.master else None
        self.bar = None
        if run.master:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.max_iters, initial=start, desc="train", dynamic_ncols=True)

    def write(self, record: dict) -> None:
        if self.file is not None:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()

    def event(self, name: str, **fields) -> None:
        self.write({"event": name, **fields})

    def say(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text)

    def step(self, it, loss, cls, reg, lr, grad_norm, data_s, step_s) -> None:
        self.bar.update(1)
        if it % self.cfg.log_interval and it != self.cfg.max_iters - 1:
            return
        rec = {
            "iter": it,
            "loss": loss.item(),
            "cls": cls.item(),
            "reg": reg.item(),
            "lr": lr,
            "grad_norm": float(grad_norm),
            "data_ms": 1e3 * data_s,
            "step_ms": 1e3 * step_s,
            "time": time.time(),
        }
        self.write(rec)
        self.bar.set_postfix(
            loss=f"{rec['loss']:.4f}", data_ms=f"{rec['data_ms']:.0f}", step_ms=f"{rec['step_ms']:.0f}"
        )

    def validation(self, done: int, result: dict) -> None:
        self.write({"iter": done, "eval": result})
        self.say(f"[iter {done}] {self.cfg.val_split}: " + format_eval(result))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.file is not None:
            self.file.close()
