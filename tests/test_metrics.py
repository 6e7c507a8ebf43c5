"""Depth metrics on hand-computed 3x4 maps, numpy and torch, and the comparison table."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from rich.console import Console

from raymvs_cli.evaluation.metrics import depth_metrics, format_depth_table, merge_depth_metrics

# GT 3x4 with two holes (0 and nan); errors at the 10 valid pixels are listed in ERR.
GT = np.array(
    [
        [10.0, 10.0, 10.0, 0.0],
        [10.0, 10.0, 10.0, 10.0],
        [10.0, 10.0, np.nan, 10.0],
    ]
)
ERR = np.array(
    [
        [0.5, -1.5, 3.0, 99.0],
        [0.0, 0.9, -5.0, 1.0],
        [2.0, -0.2, 99.0, 4.0],
    ]
)
PRED = np.nan_to_num(GT) + ERR
VALID_ERRS = np.array([0.5, 1.5, 3.0, 0.0, 0.9, 5.0, 1.0, 2.0, 0.2, 4.0])


def test_hand_computed_numpy():
    m = depth_metrics(PRED, GT)
    assert m["n_valid"] == 10
    assert m["mae"] == pytest.approx(VALID_ERRS.mean())  # 18.1 / 10
    assert m["mae"] == pytest.approx(1.81)
    # sorted: 0 .2 .5 .9 1 1.5 2 3 4 5 -> median (1 + 1.5) / 2
    assert m["median_ae"] == pytest.approx(1.25)
    assert m["pct_lt_1"] == pytest.approx(40.0)  # 0, .2, .5, .9 (1.0 is not < 1)
    assert m["pct_lt_2"] == pytest.approx(60.0)  # + 1.0, 1.5
    assert m["pct_lt_4"] == pytest.approx(80.0)  # + 2, 3
    assert "pct_lt_1int" not in m
    assert all(isinstance(v, float) for v in m.values())


def test_interval_and_custom_thresholds():
    m = depth_metrics(PRED, GT, interval=2.5, abs_thresholds=(0.5,))
    assert set(m) == {"mae", "median_ae", "pct_lt_0.5", "pct_lt_1int", "pct_lt_2int", "n_valid"}
    assert m["pct_lt_0.5"] == pytest.approx(20.0)  # 0, .2
    assert m["pct_lt_1int"] == pytest.approx(70.0)  # < 2.5
    assert m["pct_lt_2int"] == pytest.approx(90.0)  # < 5 (5.0 is not)


def test_valid_mask_and_no_valid_pixels():
    valid = np.zeros_like(GT, dtype=bool)
    valid[0, :] = True  # GT valid there: errors .5, 1.5, 3
    m = depth_metrics(PRED, GT, valid=valid)
    assert m["n_valid"] == 3
    assert m["mae"] == pytest.approx(5.0 / 3)
    empty = depth_metrics(PRED, np.zeros_like(GT), interval=1.0)
    assert empty["n_valid"] == 0
    assert math.isnan(empty["mae"]) and math.isnan(empty["pct_lt_1int"])


def test_non_finite_prediction_counts_as_failure():
    pred = PRED.copy()
    pred[1, 0] = np.nan  # error was 0
    m = depth_metrics(pred, GT)
    assert m["mae"] == math.inf
    assert m["pct_lt_1"] == pytest.approx(30.0)


def test_torch_batched_matches_numpy_and_per_sample_interval():
    pred = torch.tensor(np.stack([PRED, PRED]), dtype=torch.float32)
    gt = torch.tensor(np.stack([GT, GT]), dtype=torch.float32)
    m = depth_metrics(pred, gt, interval=torch.tensor([2.5, 1.0]))
    assert m["n_valid"] == 20
    assert m["mae"] == pytest.approx(1.81, rel=1e-6)
    # sample 0: 7 of 10 below 2.5; sample 1: 4 of 10 below 1.0
    assert m["pct_lt_1int"] == pytest.approx(55.0)
    assert m["pct_lt_2int"] == pytest.approx((9 + 6) / 20 * 100)  # < 5 and < 2
    assert isinstance(m["mae"], float)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        depth_metrics(np.zeros((2, 2)), np.zeros((2, 3)))


def test_merge_is_pixel_weighted():
    a = depth_metrics(PRED, GT)
    b = depth_metrics(np.full((1, 2), 2.0), np.full((1, 2), 1.0))
    merged = merge_depth_metrics([a, b])
    assert merged["n_valid"] == 12
    assert merged["mae"] == pytest.approx((18.1 + 2.0) / 12)
    assert merged["pct_lt_2"] == pytest.approx((6 + 2) / 12 * 100)  # b: error 1 < 2


def test_table_side_by_side():
    table = format_depth_table(
        {"coarse": depth_metrics(PRED, GT), "final": depth_metrics(np.nan_to_num(GT), GT)}
    )
    console = Console(width=120, record=True)
    console.print(table)
    text = console.export_text()
    assert "coarse" in text and "final" in text
    assert "1.81" in text and "100.00" in text and "% < 4" in text
