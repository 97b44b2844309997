"""`kpam-bt data generate CATEGORY --count N --out DIR [--split] [--seed] [--workers]`: render a frame dataset."""

from __future__ import annotations

import argparse
import sys

from kpam_bt.perception.data.generate import check_inputs, generate_dataset


def main(args: argparse.Namespace) -> int:
    """Validate, then generate (or resume) the dataset; 0 when complete, 130 when interrupted (complete shards kept)."""
    check_inputs(args.category, args.split, args.count, args.seed, args.workers)
    try:
        manifest = generate_dataset(args.category, args.split, args.count, args.out_dir, args.seed, args.workers)
    except KeyboardInterrupt:
        print(f"interrupted: the complete shards in {args.out_dir} are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    counts = ", ".join(f"{kind} {n}" for kind, n in manifest["view_counts"].items())
    print(f"{args.out_dir}: {sum(e['frames'] for e in manifest['shards'])} frames in {len(manifest['shards'])} shards ({counts})")
    return 0
