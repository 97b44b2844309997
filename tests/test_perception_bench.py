"""`kpam-bt bench perception` on a few test-split frames: the JSON contract and sane numbers."""

import json

import pytest

from kpam_bt.cli import main

pytestmark = pytest.mark.slow


def test_bench_perception_json_holds_every_key(capsys):
    assert main(["bench", "perception", "--count", "8", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    keys = {"median_mm", "p95_mm", "frac_over_2cm", "accepted_median_mm", "accepted_p95_mm", "accept_rate"}
    for category, names in (("mug", {"top_center", "bottom_center", "handle_center"}), ("shoe", {"toe_bottom", "heel_top"})):
        r = report["categories"][category]
        assert names <= set(r["keypoints"])
        for row in (r, r["baseline"]):
            assert all(keys <= set(k) for k in row["keypoints"].values())
            assert 0.0 <= row["mask_iou"] <= 1.0 and row["latency_ms"] > 0
        assert r["frames"] == 8
        assert r["baseline"]["auroc"] is None
        assert r["mask_iou"] > 0.6  # the shipped segmenter finds the object in trial views
        assert r["geometric"]["mask_iou"] > 0.6


def test_bench_perception_rejects_a_bad_count(capsys):
    assert main(["bench", "perception", "--count", "0"]) == 2
    assert "--count 0" in capsys.readouterr().err
