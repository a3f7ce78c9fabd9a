"""Would compressing the text channels pay? Measures, on a built dataset, how much zstd saves on
the episode and sample records (grouped into 4 MiB blocks, like MCAP chunks) relative to the
whole dataset, and what it costs to compress and to decompress one block per random read.

    python bench/bench_text_compression.py DATASET_DIR [--level 3]
"""

from __future__ import annotations

import argparse
import random
import statistics
import time

import zstandard

import fnav_data

BLOCK = 4 << 20


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset")
    p.add_argument("--level", type=int, default=3)
    a = p.parse_args()
    ds = fnav_data.open_dataset(a.dataset)
    core = ds._core
    texts = [core.episode(i)["json"] for i in range(ds.num_episodes)]
    texts += [core.sample(i)["json"] for i in range(len(ds))]
    blocks, cur = [], bytearray()
    for t in texts:
        cur += t
        if len(cur) >= BLOCK:
            blocks.append(bytes(cur))
            cur = bytearray()
    if cur:
        blocks.append(bytes(cur))
    cctx, dctx = zstandard.ZstdCompressor(level=a.level), zstandard.ZstdDecompressor()
    t0 = time.perf_counter()
    packed = [cctx.compress(b) for b in blocks]
    compress_s = time.perf_counter() - t0
    reads = []
    for _ in range(50):
        b = random.choice(packed)
        t0 = time.perf_counter()
        dctx.decompress(b)
        reads.append(time.perf_counter() - t0)
    text = sum(map(len, blocks))
    zipped = sum(map(len, packed))
    m = ds.manifest
    total = sum(s["bytes"] for s in m["shards"])
    print("| measure | value |\n|---|---|")
    print(f"| dataset (shards) | {total / 1e6:.1f} MB |")
    print(f"| frames | {m['counts']['frame_bytes'] / 1e6:.1f} MB ({100 * m['counts']['frame_bytes'] / total:.1f}%) |")
    print(f"| text records | {text / 1e6:.2f} MB ({100 * text / total:.2f}%) |")
    print(f"| text after zstd -{a.level} | {zipped / 1e6:.2f} MB (ratio {text / max(zipped, 1):.1f}x) |")
    print(f"| saving on the whole dataset | {100 * (text - zipped) / total:.2f}% |")
    print(f"| compress all text | {compress_s:.2f} s ({text / 1e6 / max(compress_s, 1e-9):.0f} MB/s) |")
    print(f"| decompress one 4 MiB block (a random sample read) | {1e3 * statistics.median(reads):.2f} ms median |")


if __name__ == "__main__":
    main()
