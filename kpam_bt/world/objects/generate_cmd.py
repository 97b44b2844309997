"""``kpam-bt objects generate CATEGORY --split {train,test} --count N --out DIR [--start K] [--force]``.

An instance folder that already exists under --out is never overwritten silently. When its files
are exactly what the generator writes, it is left as it is ("unchanged"). When they differ (a
user edited the mesh or object.yaml, or added a file), the command refuses, exit 2, one line per
such folder, and writes nothing, unless --force, which replaces them.

Every instance is first generated into a hidden scratch folder inside --out and compared, so
the check costs no second generation; the folders are then moved into place, each replaced only
once its new version is complete. The scratch folder is removed on any exit.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from kpam_bt.errors import UserInputError, choices
from kpam_bt.inputs import output_dir_problem


def _files(root: Path) -> dict[Path, Path]:
    return {path.relative_to(root): path for path in root.rglob("*") if path.is_file()}


def same_content(a: Path, b: Path) -> bool:
    """Whether folders `a` and `b` hold the same files with the same bytes."""
    files_a, files_b = _files(a), _files(b)
    return files_a.keys() == files_b.keys() and all(
        files_a[name].read_bytes() == files_b[name].read_bytes() for name in files_a
    )


def _replace(fresh: Path, target: Path) -> None:
    """Move `fresh` to `target`; an existing `target` is removed only once `fresh` is in its place."""
    if not target.exists():
        os.replace(fresh, target)
        return
    retired = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
    os.replace(target, retired / target.name)
    os.replace(fresh, target)
    shutil.rmtree(retired)


def _check_args(args: argparse.Namespace, installed: dict) -> None:
    problems = []
    if args.category not in installed:
        problems.append(f"category: unknown category '{args.category}' {choices(installed) if installed else '(none installed)'}")
    if args.count < 1:
        problems.append(f"--count: expected a positive number of instances, got {args.count}")
    if args.start < 0:
        problems.append(f"--start: expected an index >= 0, got {args.start}")
    problems.append(output_dir_problem(args.out_dir, "--out"))
    if any(problems):
        raise UserInputError([problem for problem in problems if problem])


def main(args: argparse.Namespace) -> int:
    """Write instances start .. start+count-1 of the split, each as its own asset directory under --out."""
    from kpam_bt import registry

    installed = registry.registrations("category")
    _check_args(args, installed)
    out_dir = Path(args.out_dir)
    category = registry.load("category", args.category)
    began = time.perf_counter()
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=".kpam_bt_generate.", dir=out_dir))
    try:
        fresh = [category.generate(args.split, index, scratch) for index in range(args.start, args.start + args.count)]
        targets = [out_dir / path.name for path in fresh]
        unchanged = {target for path, target in zip(fresh, targets) if target.exists() and same_content(path, target)}
        edited = [target for target in targets if target.exists() and target not in unchanged]
        if edited and not args.force:
            raise UserInputError([
                f"--out: {target}: exists and differs from the generated instance (edited?); not overwritten "
                f"(remove it, or pass --force to replace it)" for target in edited
            ])
        for path, target in zip(fresh, targets):
            if target in unchanged:
                print(f"{target} (unchanged)")
            else:
                _replace(path, target)
                print(target)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if created and not any(out_dir.iterdir()):
            out_dir.rmdir()
    seconds = time.perf_counter() - began
    print(f"wrote {args.count - len(unchanged)} {args.category} instances ({args.split}) to {out_dir} in {seconds:.1f} s"
          + (f"; {len(unchanged)} were already there, unchanged" if unchanged else ""))
    return 0
