"""Leaderboard-convention metrics (AV2, WOMD) of cbp_prio.metrics on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.metrics import av2_metrics, heading_from_path, womd_metrics, womd_speed_scale


def gmm_of(means: np.ndarray, probs: list[float]) -> TrajectoryGMM:
    """A mixture of the given (K, F, 2) means and mode probabilities, unit sigmas."""
    K, F = means.shape[:2]
    return TrajectoryGMM(np.log(np.asarray(probs)), means, np.zeros((K, F, 2)), np.zeros((K, F)))


def line(F: int) -> np.ndarray:
    """(F, 2) truth moving +x by 1 m per step, y = 0."""
    return np.stack([np.arange(1.0, F + 1), np.zeros(F)], axis=-1)


def av2_case() -> tuple[TrajectoryGMM, np.ndarray]:
    """F = 40 at 5 Hz. Mode A (p 0.25): 1 m left of the truth at every step (ADE 1, FDE@6s 1).
    Mode B (p 0.75): exact except 1.5 m off at step 30 (ADE 0.05, FDE 1.5) and 100 m off after 6 s.
    A 7th-ranked exact mode must be ignored (top 6)."""
    truth = line(40)
    a = truth + [0.0, 1.0]
    b = truth.copy()
    b[29, 1] = 1.5
    b[30:, 1] = 100.0
    far = [truth + [0.0, 50.0 + i] for i in range(4)]
    means = np.stack([a, b, *far, truth])
    probs = [0.25, 0.70, 0.01, 0.01, 0.01, 0.01, 0.01]
    return gmm_of(means, probs), truth


def test_av2_best_mode_by_endpoint_at_6s() -> None:
    g, truth = av2_case()
    m = av2_metrics(g, truth, np.ones(40, dtype=bool))
    p_a = 0.25 / 0.99  # top-6 renormalised
    assert m["minfde6"] == pytest.approx(1.0)
    assert m["minade6"] == pytest.approx(1.0)  # ADE of the min-FDE mode, not min over ADE (0.05)
    assert m["miss_rate"] == 0.0
    assert m["brier_minfde6"] == pytest.approx(1.0 + (1.0 - p_a) ** 2)


def test_av2_last_step_not_last_valid_and_miss() -> None:
    g, truth = av2_case()
    valid = np.ones(40, dtype=bool)
    valid[29] = False  # truth missing at 6 s: not scored even though step 28 is valid
    m = av2_metrics(g, truth, valid)
    assert all(math.isnan(float(v)) for v in m.values())
    m2 = av2_metrics(g, truth + [0.0, 2.5], np.ones(40, dtype=bool))
    # endpoint errors at step 30: A |1 - 2.5| = 1.5, B |1.5 - 2.5| = 1.0 -> best B, hit
    assert m2["minfde6"] == pytest.approx(1.0) and m2["miss_rate"] == 0.0
    m3 = av2_metrics(g, truth + [0.0, 4.0], np.ones(40, dtype=bool))
    assert m3["minfde6"] == pytest.approx(2.5) and m3["miss_rate"] == 1.0  # B: |1.5 - 4|


def test_av2_batch_and_partial_ade() -> None:
    g, truth = av2_case()
    batch = TrajectoryGMM(*(np.stack([x, x]) for x in (g.logits, g.means, g.log_sigmas, g.rho)))
    valid = np.ones((2, 40), dtype=bool)
    valid[1, :10] = False  # ADE over the 20 valid steps of the first 30
    m = av2_metrics(batch, np.stack([truth, truth]), valid)
    assert m["minade6"].shape == (2,)
    assert m["minade6"][1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not a whole number"):
        av2_metrics(g, truth, np.ones(40, dtype=bool), horizon_s=6.1)
    short = gmm_of(g.means[:, :20], [0.25, 0.70, 0.01, 0.01, 0.01, 0.01, 0.01])
    with pytest.raises(ValueError, match="needs 30 steps"):
        av2_metrics(short, truth[:20], np.ones(20, dtype=bool))


@pytest.mark.parametrize(
    ("speed", "scale"), [(0.0, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (25.0, 1.0)], ids=str
)
def test_womd_speed_scale(speed: float, scale: float) -> None:
    assert float(womd_speed_scale(np.array(speed))) == pytest.approx(scale)


def one_mode_error_at(error_xy: tuple[float, float], step: int, F: int = 40) -> tuple[TrajectoryGMM, np.ndarray]:
    truth = line(F)
    mean = truth.copy()
    mean[step] += error_xy
    return gmm_of(mean[None], [1.0]), truth


@pytest.mark.parametrize(
    ("error", "heading", "speed", "miss"),
    [
        ((1.9, 0.9), 0.0, 11.0, 0.0),  # lon 1.9 <= 2, lat 0.9 <= 1
        ((2.1, 0.0), 0.0, 11.0, 1.0),  # longitudinal miss
        ((0.0, 1.1), 0.0, 11.0, 1.0),  # lateral miss
        ((0.9, 1.9), np.pi / 2, 11.0, 0.0),  # heading +y: lon 1.9, lat -0.9
        ((1.9, 0.9), np.pi / 2, 11.0, 1.0),  # heading +y: lon 0.9, lat -1.9
        ((0.9, 0.0), 0.0, 1.0, 0.0),  # slow: thresholds halved, lon 0.9 <= 1.0
        ((1.1, 0.0), 0.0, 1.0, 1.0),
        ((1.4, 0.7), 0.0, 6.2, 0.0),  # scale 0.75: lon 1.4 <= 1.5, lat 0.7 <= 0.75
        ((1.6, 0.0), 0.0, 6.2, 1.0),
    ],
    ids=["hit", "lon-miss", "lat-miss", "rotated-hit", "rotated-miss", "slow-hit", "slow-miss", "mid-hit", "mid-miss"],
)
def test_womd_miss_at_3s(error: tuple[float, float], heading: float, speed: float, miss: float) -> None:
    g, truth = one_mode_error_at(error, 14)  # 3 s = step 15 = index 14
    m = womd_metrics(g, truth, np.ones(40, dtype=bool), np.full(40, heading), np.array(speed))
    assert m["miss_rate@3s"] == miss
    assert m["minfde@3s"] == pytest.approx(math.hypot(*error))
    assert m["miss_rate@5s"] == 0.0 and m["minfde@8s"] == 0.0


def test_womd_min_ade_and_fde_take_separate_modes_and_valid_steps() -> None:
    truth = line(40)
    a = truth + [1.0, 0.0]  # ADE 1, FDE 1
    b = truth.copy()
    b[14] += [0.0, 3.0]  # ADE@3s 3/15 = 0.2, FDE@3s 3
    g = gmm_of(np.stack([a, b]), [0.5, 0.5])
    valid = np.ones(40, dtype=bool)
    heading, speed = np.zeros(40), np.array(11.0)
    m = womd_metrics(g, truth, valid, heading, speed)
    assert m["minade@3s"] == pytest.approx(3.0 / 6)  # 2 Hz instants 0.5, 1.0, ..., 3.0 s: B is off at 3.0 only
    assert m["minfde@3s"] == pytest.approx(1.0)
    assert m["minade@8s"] == pytest.approx(3.0 / 16)
    valid[14] = False  # truth missing at 3 s: FDE / miss not scored there, ADE over the other 5 instants
    m = womd_metrics(g, truth, valid, heading, speed)
    assert math.isnan(float(m["minfde@3s"])) and math.isnan(float(m["miss_rate@3s"]))
    assert m["minade@3s"] == pytest.approx(0.0)
    assert m["minfde@5s"] == pytest.approx(0.0)


def test_womd_ade_interpolates_to_2hz_instants() -> None:
    truth = line(40)
    mean = truth.copy()
    mean[1] += [0.0, 2.0]  # 0.4 s
    mean[2] += [0.0, 4.0]  # 0.6 s -> 0.5 s interpolated: 3 m off; 1.0 s (step 4) exact
    g = gmm_of(mean[None], [1.0])
    valid = np.ones(40, dtype=bool)
    m = womd_metrics(g, truth, valid, np.zeros(40), np.array(11.0))
    assert m["minade@3s"] == pytest.approx(3.0 / 6)
    valid[1] = False  # 0.5 s needs both neighbours
    m = womd_metrics(g, truth, valid, np.zeros(40), np.array(11.0))
    assert m["minade@3s"] == pytest.approx(0.0)


def test_heading_from_path() -> None:
    xy = np.stack([np.zeros(5), np.arange(5.0)], axis=-1)  # +y
    h = heading_from_path(xy, np.ones(5, dtype=bool), np.array(0.0))
    np.testing.assert_allclose(h, np.pi / 2)
    still = np.zeros((5, 2))
    np.testing.assert_allclose(heading_from_path(still, np.ones(5, dtype=bool), np.array(1.0)), 1.0)
