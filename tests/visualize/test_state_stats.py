"""SGE's slots by age, on hand-made frames: ages, feature change and centre drift by hand."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from sgetaichi.visualize.state_stats import format_age_stats, slot_age_stats


def _rec(ids, feats, means, x):
    pose = np.eye(4)
    pose[0, 3] = x            # the ego moves along +x in the global frame
    g = SimpleNamespace(slot_id=np.array(ids), feats=np.array(feats, float), means=np.array(means, float))
    return SimpleNamespace(gaussians=g, ego_to_global=pose)


def test_ages_change_and_drift_by_hand():
    # frame 0: slots 0, 1 fresh. frame 1 (ego 1 m forward): slot 0 carried, its feature doubled, its
    # centre where its motion puts it; slot 2 fresh. frame 2 (ego 1 m more): slots 0 and 2 carried,
    # slot 0 decoded 0.5 m off its moved centre; slot 3 fresh.
    r0 = _rec([0, 1], [[3, 4], [1, 0]], [[10, 0, 0], [5, 0, 0]], 0.0)
    r1 = _rec([0, 2], [[6, 8], [0, 2]], [[9, 0, 0], [7, 0, 0]], 1.0)
    r2 = _rec([0, 2, 3], [[6, 8], [0, 1], [5, 0]], [[8, 0.5, 0], [6, 0, 0], [1, 1, 0]], 2.0)
    s = slot_age_stats([r0, r1, r2])
    assert s["0"] == {"slots": 4, "feat_norm": pytest.approx((5 + 1 + 2 + 5) / 4), "feat_change": s["0"]["feat_change"],
                      "drift_m": s["0"]["drift_m"]}
    assert math.isnan(s["0"]["feat_change"]) and math.isnan(s["0"]["drift_m"])
    # age 1: slot 0 at frame 1 (change |(3,4)| / 5 = 1, drift 0) and slot 2 at frame 2 (change 1 / 2, drift 0)
    assert s["1"]["slots"] == 2 and s["1"]["feat_change"] == pytest.approx(0.75) and s["1"]["drift_m"] == 0.0
    assert s["1"]["feat_norm"] == pytest.approx((10 + 1) / 2)
    # age 2: slot 0 at frame 2: no change, 0.5 m off where the ego motion puts its last centre
    assert s["2"] == {"slots": 1, "feat_norm": 10.0, "feat_change": 0.0, "drift_m": pytest.approx(0.5)}
    assert s["3-5"]["slots"] == 0 and math.isnan(s["3-5"]["feat_norm"])
    assert "age (frames)" in format_age_stats(s)


def test_records_without_slot_ids_are_an_error():
    rec = _rec([0], [[1, 0]], [[0, 0, 0]], 0.0)
    rec.gaussians.slot_id = None
    with pytest.raises(ValueError, match="no slot ids"):
        slot_age_stats([rec])
    with pytest.raises(ValueError, match="at least one frame"):
        slot_age_stats([])
