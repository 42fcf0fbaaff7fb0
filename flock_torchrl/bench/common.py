"""Timing helpers shared by the `flock-bench` subcommands: machine header, clocks, interleaved
repeats, table printing."""

from __future__ import annotations

import argparse
import gc
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch

from flock_torchrl.results import write_json_atomic


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict:
    import tensordict
    import torchrl
    out = {"python": platform.python_version(), "torch": torch.__version__,
           "torchrl": torchrl.__version__, "tensordict": tensordict.__version__}
    try:
        import vmas
        out["vmas"] = getattr(vmas, "__version__", "unknown")
    except ImportError:
        out["vmas"] = None
    return out


def git_state(path: str | None = None) -> dict:
    """Commit and uncommitted-change flag of the repository the package runs from."""
    import subprocess
    from pathlib import Path
    cwd = path or str(Path(__file__).resolve().parent)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    files = [line[3:] for line in dirty.splitlines() if line.strip()]
    return {"commit": commit or None, "dirty": bool(files) if commit else None,
            "modified_files": files}


def loadavg() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None


def header(threads: int) -> dict:
    return {"cpu": cpu_model(), "logical_cpus": os.cpu_count(), "threads": threads,
            "torch_num_threads": torch.get_num_threads(), "loadavg_1_5_15": loadavg(),
            "versions": versions(), "platform": platform.platform(),
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def format_load(load) -> str:
    return " ".join(f"{x:.2f}" for x in load or ())


def clock() -> tuple[float, float]:
    """(wall, process CPU) seconds."""
    return time.perf_counter(), time.process_time()


def since(t0: tuple[float, float]) -> tuple[float, float]:
    wall, cpu = clock()
    return wall - t0[0], cpu - t0[1]


def interleaved(fns: dict[str, Callable[[], tuple[float, float]]],
                repeats: int) -> dict[str, dict[str, list[float]]]:
    """Call each timing function once per repeat, alternating (A, B, A, B, ...).

    Each returns (wall, CPU) seconds; the result holds both lists per name.
    """
    times = {name: {"wall_s": [], "cpu_s": []} for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            gc.collect()
            wall, cpu = fn()
            times[name]["wall_s"].append(wall)
            times[name]["cpu_s"].append(cpu)
    return times


def cpu_over_wall(times: dict[str, dict[str, list[float]]], names) -> float:
    """Process CPU time over wall time of `names`' repeats (below 1: waited for a core)."""
    wall = sum(sum(times[n]["wall_s"]) for n in names)
    return sum(sum(times[n]["cpu_s"]) for n in names) / wall if wall > 0 else float("nan")


def spread(values: list[float]) -> float:
    """(max - min) / median of a figure's repeats."""
    med = statistics.median(values)
    return (max(values) - min(values)) / med if med > 0 else float("nan")


def fmt_rate(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def print_table(cols: list[str], lines: list[list[str]], out=None, left: int = 0) -> None:
    """Right-aligned columns (the first `left` columns left-aligned)."""
    out = out or sys.stdout
    widths = [max(len(c), *(len(line[i]) for line in lines)) if lines else len(c)
              for i, c in enumerate(cols)]

    def fmt(cells):
        return "  ".join(x.ljust(w) if i < left else x.rjust(w)
                         for i, (x, w) in enumerate(zip(cells, widths)))
    print(fmt(cols), file=out)
    for line in lines:
        print(fmt(line), file=out)


def write_json(path: str | None, result: dict) -> None:
    if path:
        write_json_atomic(path, result, default=str)
        print(f"wrote {path}")


def int_at_least(name: str, minimum: int = 1) -> Callable[[str], int]:
    """An argparse type: an integer >= `minimum`, named in the error."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: not an integer") from error
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{name}={value}: must be >= {minimum}")
        return value
    return parse


def positive_int_list(name: str) -> Callable[[str], list[int]]:
    """An argparse type: comma-separated integers >= 1."""
    def parse(text: str) -> list[int]:
        try:
            values = [int(x) for x in text.split(",") if x.strip()]
        except ValueError as error:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: not integers") from error
        if not values or any(v < 1 for v in values):
            raise argparse.ArgumentTypeError(f"{name}={text!r}: integers >= 1, please")
        return values
    return parse


def json_output(text: str) -> str:
    """An argparse type: a path a JSON file can be written to (no file where a folder must be)."""
    for parent in Path(text).expanduser().absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"--json={text!r}: {parent} is not a folder")
            break
    return text

