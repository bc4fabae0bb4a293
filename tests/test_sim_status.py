"""Trajectory statuses: codes, labels, severity order, counting."""

from __future__ import annotations

import pytest
import torch

from isps_torch.sim import TrajectoryStatus, count_statuses, status_labels


def test_codes_and_labels():
    assert [int(s) for s in TrajectoryStatus] == [0, 1, 2]
    assert [s.label for s in TrajectoryStatus] == ["ok", "left_box", "non_finite"]
    assert status_labels() == ("ok", "left_box", "non_finite")
    assert TrajectoryStatus.from_label("left_box") is TrajectoryStatus.LEFT_BOX
    with pytest.raises(ValueError, match="unknown trajectory status"):
        TrajectoryStatus.from_label("exploded")


def test_worse_is_larger():
    assert max(TrajectoryStatus.OK, TrajectoryStatus.LEFT_BOX) is TrajectoryStatus.LEFT_BOX
    assert max(TrajectoryStatus.NON_FINITE, TrajectoryStatus.LEFT_BOX) is TrajectoryStatus.NON_FINITE


def test_count_statuses_includes_zeros():
    codes = torch.tensor([0, 0, 2, 0], dtype=torch.int64)
    assert count_statuses(codes) == {"ok": 3, "left_box": 0, "non_finite": 1}
    assert count_statuses(torch.zeros(0, dtype=torch.int64)) == {"ok": 0, "left_box": 0, "non_finite": 0}
    with pytest.raises(ValueError, match="status codes"):
        count_statuses(torch.tensor([3]))
