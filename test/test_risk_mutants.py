"""Intention risk cases that mutation testing found unchecked (issue 17): scene probabilities
that do not sum to 1 (CONTRACT.md: the conflict probability is the probability-weighted share
of conflicting scenes), a non-default kinematic turn rate reaching the predicted headings, and
malformed scene arrays refused. Expectations are worked out by hand below."""

from __future__ import annotations

import numpy as np
import pytest

from pdpp_ros.evaluate.metrics import MetricConfig
from pdpp_ros.evaluate.risk import RiskConfig, intention_risk
from pdpp_ros.schema import AgentClass

CAR = int(AgentClass.CAR)
T = 10


def ego_and_crossing_car(final_y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego: a 4.5 m x 2 m car parked at the origin heading +x (box y -1..1). Other: a 4.5 m x
    1.8 m car at (0, 4) heading +x, creeping straight down -y to ``final_y`` over 4 s."""
    sc = np.zeros((1, 1, 2, T, 2))
    sc[0, 0, 1, :, 1] = np.linspace(4.0, final_y, T + 1)[1:]
    current = np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    size = np.array([[4.5, 2.0], [4.5, 1.8]])
    return sc, current, size


def test_kappa_max_of_the_config_turns_the_predicted_boxes() -> None:
    """The other car moves 1.5 m (4 -> 2.5). Facing the motion (a large turn rate), its box
    spans y 2.5 - 2.25 = 0.25 .. 4.75 at the end and overlaps the ego (y <= 1). Turning at most
    0.01 rad/m it keeps heading ~+x (0.015 rad): its box spans y >= 2.5 - 0.9 - 2.25 * 0.015 >
    1.5, no overlap, and the clearance is about 2.5 - 0.9 - 0.03 - 1 = 0.57 m. At the
    default 0.4 rad/m (turned 0.6 rad) its lower edge is at 2.5 - 2.25 sin 0.6 - 0.9 cos 0.6 =
    0.49: an overlap, so a config that did not reach the headings would show one."""
    sc, current, size = ego_and_crossing_car(2.5)
    classes = np.array([CAR, CAR])

    def risk(kappa: float):
        cfg = RiskConfig(metrics=MetricConfig(kappa_max=kappa))
        return intention_risk(sc, [[1.0]], current, classes, size, [], config=cfg)

    assert risk(100.0).conflict_prob[0] == 1.0
    slow = risk(0.01)
    assert slow.conflict_prob[0] == 0.0
    assert 0.5 < slow.min_clearance_m[0] < 0.6
    assert risk(0.4).conflict_prob[0] == 1.0  # the default, by hand above


def test_scene_probabilities_are_normalised_per_intention() -> None:
    """Two scenes with weights 0.3 and 0.1 (sum 0.4, as an unnormalised selector might give):
    the conflicting one carries 0.3 / 0.4 = 0.75 of the conflict probability; the clearance is
    weighted the same way (0 for the conflicting scene)."""
    conflict, _, _ = ego_and_crossing_car(0.0)  # drives into the ego
    clear, current, size = ego_and_crossing_car(4.0)  # stays 4 - 0.9 - 1 = 2.1 m away
    sc = np.concatenate([conflict, clear], axis=1)
    r = intention_risk(sc, [[0.3, 0.1]], current, np.array([CAR, CAR]), size, [])
    np.testing.assert_allclose(r.conflict_prob, [0.75], atol=1e-12)
    np.testing.assert_allclose(r.min_clearance_m, [0.25 * 2.1], atol=1e-9)


@pytest.mark.parametrize("shape", [(1, 2, T, 2), (1, 1, 2, T, 3)])
def test_malformed_scenes_are_refused(shape) -> None:
    current = np.zeros((2, 3))
    size = np.array([[4.5, 2.0], [4.5, 1.8]])
    with pytest.raises(ValueError, match=r"want \(I, S, N, T, 2\)"):  # named, not a numpy error
        intention_risk(np.zeros(shape), [[1.0]], current, np.array([CAR, CAR]), size, [])
