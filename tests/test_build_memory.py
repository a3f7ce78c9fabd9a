"""The build's memory does not grow with the size of its input files: annotation lists are
streamed, one entry at a time (ScaleVLN's and DAgger's `annotations.json` run to hundreds of MB)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fnav_data import synthetic
from fnav_helpers import SIZE

ENTRIES = 1500
#: Bytes of an unread field per entry in the padded file (about 75 MB in all).
PADDING = 50_000


def write_annotations(root: Path, padding: int) -> Path:
    """A StreamVLN set whose entries all use one video's frames, with ``padding`` bytes of an
    extra (unread) field per entry."""
    fx = synthetic.write_streamvln(root, n_videos=1, instructions_per_video=1, size=SIZE, seed=3, episode_len=(5, 5))
    (entry,) = json.loads(Path(fx.annotations_path).read_text())
    with open(fx.annotations_path, "w") as f:
        f.write("[")
        for i in range(ENTRIES):
            f.write(("," if i else "") + json.dumps(entry | {"id": i, "notes": "x" * padding}))
        f.write("]")
    return Path(fx.dataset_root)


def file_size(root: Path) -> int:
    return (root / "annotations.json").stat().st_size


def peak_rss_mib(source: Path, out: Path) -> float:
    """Peak RSS of a fresh interpreter that imports fnav_data and builds ``source``."""
    # VmHWM, not ru_maxrss: Linux carries the forking parent's (pytest's) RSS into a child's ru_maxrss.
    program = (
        "import sys, fnav_data\n"
        "fnav_data.build_shards([f'streamvln:{sys.argv[1]}'], sys.argv[2], workers=1)\n"
        "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM:')))\n"
    )
    done = subprocess.run([sys.executable, "-c", program, str(source), str(out)], capture_output=True, text=True,
                          timeout=300, check=True)
    return int(done.stdout.split()[-1]) / 1024


def test_peak_memory_does_not_grow_with_the_annotation_file(tmp_path):
    small = write_annotations(tmp_path / "small", padding=0)
    large = write_annotations(tmp_path / "large", padding=PADDING)
    grown_mib = (file_size(large) - file_size(small)) / 2**20
    assert grown_mib > 70
    rss_small = peak_rss_mib(small, tmp_path / "ds-small")
    rss_large = peak_rss_mib(large, tmp_path / "ds-large")
    # Held whole, the file alone would add its 70+ MiB (and its parsed entries more).
    assert rss_large - rss_small < 12, (rss_small, rss_large, grown_mib)
