"""`kpam-bt report DIR [--out FILE.html]`: the report of the campaigns in DIR (kpam_bt/eval/report.py); prints its path."""

from __future__ import annotations

import argparse

from kpam_bt.eval.report import write_report


def main(args: argparse.Namespace) -> int:
    print(f"report: {write_report(args.folder, args.out_path)}")
    return 0
