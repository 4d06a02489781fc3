import math

import pytest
import torch

from localizer.losses import contrastive_loss, label_window_loss, rotation_l1_loss, translation_loss


def test_contrastive_loss_by_hand():
    s = torch.zeros(2, 2, 3, 3)
    s[0, 0, 1, 1], s[0, 1, 0, 0] = 0.9, 0.5  # ground 0: positive peak 0.9, negative 0.5
    s[1, 1, 2, 2], s[1, 0, 0, 2] = 0.4, 0.6  # ground 1: positive 0.4, negative 0.6
    expected = 0.5 * (math.log1p(math.exp(10 * (0.5 - 0.9))) + math.log1p(math.exp(10 * (0.6 - 0.4))))
    assert float(contrastive_loss(s)) == pytest.approx(expected, rel=1e-6)


def test_contrastive_loss_falls_when_the_positive_peak_rises():
    s = torch.rand(4, 4, 5, 5) * 0.5
    before = contrastive_loss(s)
    s2 = s.clone()
    for i in range(4):
        s2[i, i, 2, 2] = 0.95
    assert contrastive_loss(s2) < before


def test_label_window_loss_is_zero_when_the_global_peak_is_near_the_label():
    maps = torch.zeros(1, 20, 20)
    maps[0, 10, 12] = 1.0
    assert float(label_window_loss(maps, torch.tensor([[10.0, 10.0]]), radius_m=2.0, metres_per_cell=1.0)) == 0.0
    maps[0, 3, 3] = 2.0  # a stronger peak far from the label
    assert float(label_window_loss(maps, torch.tensor([[10.0, 10.0]]), radius_m=2.0, metres_per_cell=1.0)) == pytest.approx(1.0)
    # ceil(5 m / 0.78 m) = 7 cells: a peak 7 cells away is inside, 8 is not.
    m = torch.zeros(1, 30, 30)
    m[0, 15, 22] = 1.0
    assert float(label_window_loss(m, torch.tensor([[15.0, 15.0]]), 5.0, 0.78)) == 0.0
    m[0, 15, 22], m[0, 15, 23] = 0.0, 1.0
    assert float(label_window_loss(m, torch.tensor([[15.0, 15.0]]), 5.0, 0.78)) == pytest.approx(1.0)


def test_translation_loss_adds_lambda_term_and_rotation_l1():
    s = torch.rand(3, 3, 8, 8)
    base, parts = translation_loss(s, None)
    assert set(parts) == {"contrastive"}
    total, parts = translation_loss(s, torch.full((3, 2), 4.0), lambda_weight=1.0, radius_m=1.0, metres_per_cell=1.0)
    assert float(total) == pytest.approx(parts["contrastive"] + parts["label_window"], rel=1e-5)
    assert float(rotation_l1_loss(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[0.0, 2.5, 3.0]]))) == pytest.approx(1.5)
