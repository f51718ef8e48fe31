"""Dotted paths into nested results: keys that hold dots, list indices, flat rows, and what is absent."""

import pytest

from unisplat.dotted import get, lookup
from unisplat.grid import result_value
from unisplat.metrics import GroundingMetric


def test_names_that_hold_dots_list_indices_and_flat_rows():
    results = {"grounding": {"overall": {"acc_0.25": 0.4, "acc_0": 9.0, "top1_0.50": 0.2}},
               "pose": {"auc": [0.1, 0.2, 0.3]}, "val/psnr": 14.0, "a.b": 1.0}
    assert lookup(results, "grounding.overall.acc_0.25") == 0.4
    assert lookup(results, "grounding.overall.top1_0.50") == 0.2
    assert lookup(results, "grounding.overall.acc_0") == 9.0  # the shorter key sharing the prefix
    assert lookup(results, "pose.auc.2") == 0.3
    assert lookup(results, "a.b") == 1.0 and lookup(results, "val/psnr") == 14.0
    for absent in ("grounding.overall.acc_0.75", "pose.auc.7", "pose.auc.2.x", "nope", "pose.auc.-1"):
        with pytest.raises(KeyError):
            lookup(results, absent)
        assert get(results, absent) is None and result_value(results, absent) is None
    assert get(None, "a") is None and get(results, "nope", default=-1) == -1


def test_the_grounding_metric_keys_are_reachable():
    """The keys GroundingMetric writes (threshold in the name) are what a grid column names."""
    metric = GroundingMetric()
    row = metric.compute()
    name = next(iter(row))
    for key in row[name]:
        assert lookup({"grounding": row}, f"grounding.{name}.{key}") is row[name][key]
