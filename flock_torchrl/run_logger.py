"""Scalars of a run, written through torchrl's loggers (CSV by default)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torchrl.record.loggers import get_logger

from flock_torchrl.config import LoggerConfig


class RunLogger:
    """Fans scalars out to every configured torchrl logger; `step` is the frame count.
    `hparams` are logged once, when a run starts (None when it resumes)."""

    def __init__(self, log_dir: Path, cfg: LoggerConfig, hparams: dict[str, Any] | None):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.loggers = {}
        for backend in cfg.backends:
            kwargs = {}
            if backend == "wandb":
                kwargs["wandb_kwargs"] = {"project": cfg.project, "dir": str(log_dir)}
            if backend == "mlflow":
                kwargs["mlflow_kwargs"] = {"experiment_name": cfg.project}
            self.loggers[backend] = get_logger(backend, logger_name=str(log_dir),
                                               experiment_name="train", **kwargs)
        if hparams is None:
            return
        for logger in self.loggers.values():
            try:
                logger.log_hparams(_flatten(hparams))
            except (NotImplementedError, TypeError):
                pass

    def log(self, scalars: dict[str, float], step: int) -> None:
        for logger in self.loggers.values():
            for name, value in scalars.items():
                if isinstance(value, (int, float)):
                    logger.log_scalar(name, float(value), step=step)


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value if isinstance(value, (int, float, str, bool)) else str(value)
    return out
