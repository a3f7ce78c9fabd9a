"""What the ``fnav-data`` subcommands share: the program's name, progress bars, byte sizes."""

from __future__ import annotations

import argparse
import sys


PROG = "fnav-data"


class TqdmProgress:
    """The core's progress protocol on tqdm bars: one bar per stage, with rate and ETA."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None

    def stage(self, name: str, total: int) -> None:
        self.close()
        if self.enabled:
            from tqdm import tqdm

            unit = "frame" if "frame" in name else "item"
            self.bar = tqdm(total=total, desc=name, unit=unit, unit_scale=total >= 10_000,
                            dynamic_ncols=True, file=sys.stderr)

    def advance(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def parse_bytes(text: str) -> int:
    units = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
    t = text.strip().lower().removesuffix("ib").removesuffix("b")
    try:
        if t and t[-1] in units:
            return int(float(t[:-1]) * units[t[-1]])
        return int(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size like 512M or 2G, not {text!r}") from None


def size_flag(n: int) -> str:
    """A byte count as --shard-size takes it (1G, 512M, ...)."""
    for unit, shift in (("T", 40), ("G", 30), ("M", 20), ("K", 10)):
        if n >= 1 << shift and n % (1 << shift) == 0:
            return f"{n >> shift}{unit}"
    return str(n)


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return str(n)
