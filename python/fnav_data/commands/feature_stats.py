"""``fnav-data feature-stats``: covariance, eigendecomposition and whitening of a feature cache."""

from __future__ import annotations

import argparse
import textwrap
import time

from fnav_data import _core
from fnav_data.commands.common import TqdmProgress


def add_feature_stats_command(subcommands) -> None:
    s = subcommands.add_parser(
        "feature-stats",
        help="covariance, eigendecomposition and whitening matrix of a complete feature cache",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            output, beside stats.npy in DIR/features/NAME/: covariance.npy (float32 [dim, dim], ddof 0),
            eigenvalues.npy (float64 [dim], descending), eigenvectors.npy (float32 [dim, dim], one per
            row) and whitening.npy (float32 [dim, dim], W = V diag(1/sqrt(eigenvalue + eps)) V^T), with
            their checksums, eps, the row count and the dataset id in meta.json. Every row is checked
            against its checksum as it is read; the output is identical at any --threads.

            example:
              fnav-data feature-stats data/r2r vggt --eps 1e-4"""),
    )
    s.add_argument("path")
    s.add_argument("name", help="the feature cache (features/NAME)")
    s.add_argument("--eps", type=float, default=_core.DEFAULT_STATS_EPS,
                   help="added to each eigenvalue before the inverse square root (default %(default)s)")
    s.add_argument("--threads", type=int, default=_core.DEFAULT_STATS_THREADS,
                   help="threads (default %(default)s: one per core); output is identical at any count")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    s.set_defaults(handler=_cmd_feature_stats)


def _cmd_feature_stats(args) -> int:
    from fnav_data.features import feature_stats

    progress = TqdmProgress(not args.quiet)
    started = time.perf_counter()
    try:
        meta = feature_stats(args.path, args.name, eps=args.eps, threads=args.threads, progress=progress)
    finally:
        progress.close()
    seconds = time.perf_counter() - started
    cov = meta["covariance"]
    from fnav_data.features import open_features

    values = open_features(args.path, args.name).eigenvalues
    top = ", ".join(f"{v:.4g}" for v in values[:3])
    above = int((values > cov["eps"]).sum())
    print(f"feature cache {meta['name']}: covariance of {cov['rows']} rows x {meta['dim']} dims in {seconds:.1f} s "
          f"({cov['rows'] / max(seconds, 1e-9):,.0f} rows/s)")
    print(f"  eigenvalues {top}, ...; {above} of {len(values)} above eps {cov['eps']:g}")
    print("  wrote covariance.npy, eigenvalues.npy, eigenvectors.npy, whitening.npy (checksums in meta.json)")
    return 0
