"""Files that report on a model: training metrics (metrics.csv, loss.png) and evaluation results (a CSV or
JSON table, a reward-by-horizon figure). Plain bytes out, written by the caller (atomically)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

HORIZON_FIELDS = ("horizon", "rows", "mse", "r2", "mse_mean", "mse_ridge")
OPTIONAL_FIELDS = ("mse_ridge_train", "mse_state_network")  # --ridge-train; a model of a mean forecast
REPORT_FORMATS = {".json": "json", ".csv": "csv"}


def metrics_csv(train_loss: list[float], val_loss: list[float], best_epoch: int) -> bytes:
    """One row per epoch (1-based): epoch, train_loss, val_loss, best (1 on the kept epoch)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["epoch", "train_loss", "val_loss", "best"])
    for i, (lt, lv) in enumerate(zip(train_loss, val_loss, strict=True)):
        w.writerow([i + 1, repr(float(lt)), repr(float(lv)), int(i == best_epoch)])
    return buf.getvalue().encode()


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def loss_png(train_loss: list[float], val_loss: list[float], best_epoch: int) -> bytes:
    """Training and validation loss by epoch (log scale), the kept epoch marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    epochs = range(1, len(train_loss) + 1)
    ax.plot(epochs, train_loss, label="training")
    ax.plot(epochs, val_loss, label="validation")
    ax.axvline(best_epoch + 1, color="grey", ls=":", label=f"kept (epoch {best_epoch + 1})")
    if all(v > 0 for v in [*train_loss, *val_loss]):
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (standardized reward units)")
    ax.legend()
    fig.tight_layout()
    return _png(fig)


def report_format(path: str | Path) -> str:
    """ "json" or "csv" from an evaluation output's extension; ValueError for anything else."""
    ext = Path(path).suffix.lower()
    if ext not in REPORT_FORMATS:
        raise ValueError(f"--out {path}: unknown file type {ext or '(none)'!r}; use .json or .csv")
    return REPORT_FORMATS[ext]


def report_bytes(report: dict, fmt: str) -> bytes:
    """An evaluation report as JSON (the whole document) or CSV (one row per horizon)."""
    if fmt == "json":
        return (json.dumps(report, indent=1, allow_nan=False) + "\n").encode()
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    fields = [
        *HORIZON_FIELDS,
        *(k for k in OPTIONAL_FIELDS if report["horizons"] and k in report["horizons"][0]),
    ]
    w.writerow([*fields, "split"])
    for h in report["horizons"]:
        w.writerow([_cell(h.get(k)) for k in fields] + [report.get("split", "")])
    return buf.getvalue().encode()


def _cell(v: Any) -> str:
    if v is None:
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def horizon_png(report: dict) -> bytes:
    """R^2 by horizon (network), and the MSE of the network, the mean and the ridge reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [h for h in report["horizons"] if h["mse"] is not None]
    hs = [h["horizon"] for h in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(hs, [math.nan if h["r2"] is None else h["r2"] for h in rows], marker="o")
    a1.axhline(0.0, color="grey", lw=0.8)
    a1.set_xlabel("horizon (steps ahead)")
    a1.set_ylabel("R$^2$ of the predicted reward")
    curves = [("mse", "MPEN"), ("mse_mean", "mean"), ("mse_ridge", "ridge (in sample)")]
    if rows and rows[0].get("mse_ridge_train") is not None:
        curves.append(("mse_ridge_train", "ridge (fitted on --ridge-train)"))
    for key, label in curves:
        a2.plot(hs, [math.nan if h[key] is None else h[key] for h in rows], marker="o", label=label)
    a2.set_xlabel("horizon (steps ahead)")
    a2.set_ylabel("MSE (reward units$^2$)")
    a2.legend()
    fig.suptitle(f"{report.get('split', 'all')} rows: {report['rows']:,} in {report['episodes']:,} episodes")
    fig.tight_layout()
    return _png(fig)
