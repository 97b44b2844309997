"""``kpam-bt objects generate CATEGORY --split {train,test} --count N --out DIR [--start K]``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from kpam_bt.errors import UserInputError, choices


def main(args: argparse.Namespace) -> int:
    """Write instances start .. start+count-1 of the split, each as its own asset directory under --out."""
    from kpam_bt import registry

    installed = registry.registrations("category")
    if args.category not in installed:
        raise UserInputError(f"category: unknown category '{args.category}' {choices(installed) if installed else '(none installed)'}")
    if args.count < 1:
        raise UserInputError(f"--count: expected a positive number of instances, got {args.count}")
    if args.start < 0:
        raise UserInputError(f"--start: expected an index >= 0, got {args.start}")
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserInputError(f"--out: {out_dir} exists and is not a folder")
    category = registry.load("category", args.category)
    began = time.perf_counter()
    for index in range(args.start, args.start + args.count):
        print(category.generate(args.split, index, out_dir))
    seconds = time.perf_counter() - began
    print(f"wrote {args.count} {args.category} instances ({args.split}) to {out_dir} in {seconds:.1f} s")
    return 0
