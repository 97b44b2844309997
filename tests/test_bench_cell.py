"""`kpam-bt bench cell`: runs, and its last line is the JSON the docs promise."""

import json

from kpam_bt.cli import main


def test_bench_cell_json(capsys):
    assert main(["bench", "cell", "--count", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(report) == {"build_with_object_ms", "render_640x480_ms", "render_320x240_wrist_ms", "count"}
    assert set(report["render_640x480_ms"]) == {"wrist", "fixed"}
    assert all(v > 0 for v in report["render_640x480_ms"].values())


def test_bench_cell_rejects_a_zero_count(capsys):
    assert main(["bench", "cell", "--count", "0"]) == 2
    assert "--count 0" in capsys.readouterr().err
