"""Labels of the losses: node overlap kernel, matching weights, candidate labels."""

import math

import numpy as np
import pytest
import torch

from pcreg.losses import candidate_labels, matching_weights, node_overlap


def _translation(x, y=0.0, z=0.0, dtype=torch.float32):
    T = torch.eye(4, dtype=dtype)
    T[:3, 3] = torch.tensor([x, y, z], dtype=dtype)
    return T


def test_overlap_kernel_values():
    p = torch.zeros(1, 3, dtype=torch.float64)
    sigma = 0.5
    d = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0, 3.0], dtype=torch.float64)
    q = torch.stack([d * sigma, torch.zeros_like(d), torch.zeros_like(d)], dim=1)
    o = node_overlap(p, q, torch.eye(4, dtype=torch.float64), sigma)[0]
    expected = [(1 - x / 2) ** 2 * (1 + x / 4) if x < 2 else 0.0 for x in d.tolist()]
    assert o.tolist() == pytest.approx(expected, abs=1e-12)
    assert o[0] == 1 and o[2] == pytest.approx(5 / 16) and o[4] == 0 and o[5] == 0


def test_overlap_uses_the_transform_and_orientation():
    target = torch.tensor([[1.0, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 0, 0]])
    source = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])          # target = source + (1, 0, 0)
    o = node_overlap(target, source, _translation(1.0), sigma=0.1)
    assert o.shape == (3, 2)
    assert torch.equal(o, torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    # numpy transforms are accepted too, and no gradient flows
    target.requires_grad_(True)
    o2 = node_overlap(target, source, np.asarray(_translation(1.0)), sigma=0.1)
    assert not o2.requires_grad and torch.equal(o, o2)


def test_matching_weights_mutual_max_and_threshold():
    o = torch.tensor([[0.9, 0.5, 0.0],
                      [0.95, 0.3, 0.0],
                      [0.0, 0.0, 0.05]])
    W = matching_weights(o, 0.1)
    # (1, 0) is the max of row 1 and column 0; row 0's max (0.9) is not its column's max;
    # (2, 2) is a mutual max but below the threshold.
    expected = torch.zeros(3, 3)
    expected[1, 0] = 0.95
    assert torch.equal(W, expected)
    assert matching_weights(torch.zeros(0, 4), 0.1).shape == (0, 4)


def test_matching_weights_identity_pairs():
    o = torch.eye(4) * 0.8
    assert torch.equal(matching_weights(o, 0.1), o)
    assert torch.equal(matching_weights(o, 0.8), torch.zeros(4, 4))      # strictly greater


def test_candidate_labels():
    anchors = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    T = _translation(0.0, 1.0)                                          # candidates are 1 m below in y
    cands = torch.tensor([
        [[0.0, -1.0, 0.02], [0.0, -1.0, 0.055], [0.0, -1.0, 0.0]],     # positive: slot 2 (dist 0)
        [[10.0, -1.0, 0.2], [10.0, -1.0, 0.3], [10.0, -1.0, 0.0]],      # slot 2 is nearest but invalid
        [[20.0, -1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
    ])
    mask = torch.tensor([[True, True, True], [True, True, False], [False, False, False]])
    lab = candidate_labels(cands, mask, anchors, T, 0.05, 0.06)
    assert lab.positive_index.tolist()[:2] == [2, 0]
    assert lab.row_mask.tolist() == [True, False, False]
    assert lab.excluded.tolist() == [[True, True, False], [False, False, True], [True, True, True]]
    assert lab.distances[0, 2] == pytest.approx(0.0, abs=1e-6)
    assert math.isinf(lab.distances[1, 2])


def test_candidate_labels_empty():
    lab = candidate_labels(torch.zeros(0, 5, 3), torch.zeros(0, 5, dtype=torch.bool), torch.zeros(0, 3),
                           torch.eye(4), 0.05, 0.06)
    assert lab.row_mask.shape == (0,) and lab.excluded.shape == (0, 5)
    lab = candidate_labels(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool), torch.zeros(2, 3),
                           torch.eye(4), 0.05, 0.06)
    assert lab.row_mask.tolist() == [False, False]


@pytest.mark.parametrize("call, exc, match", [
    (lambda: node_overlap(torch.zeros(3, 4), torch.zeros(2, 3), torch.eye(4), 0.1), ValueError, "target_nodes"),
    (lambda: node_overlap(torch.zeros(5, 3).T, torch.zeros(2, 3), torch.eye(4), 0.1), ValueError, "transposed"),
    (lambda: node_overlap(np.zeros((3, 3)), torch.zeros(2, 3), torch.eye(4), 0.1), TypeError, "torch.Tensor"),
    (lambda: node_overlap(torch.zeros(3, 3), torch.zeros(2, 3), torch.eye(4), 0.0), ValueError, "sigma"),
    (lambda: node_overlap(torch.zeros(3, 3), torch.zeros(2, 3), torch.eye(4)[:3], 0.1), ValueError, "3x4"),
    (lambda: node_overlap(torch.zeros(3, 3), torch.zeros(2, 3), 2 * torch.eye(4), 0.1), ValueError, "rigid"),
    (lambda: node_overlap(torch.zeros(3, 3, dtype=torch.long), torch.zeros(2, 3), torch.eye(4), 0.1), TypeError,
     "floating"),
    (lambda: matching_weights(torch.zeros(3), 0.1), ValueError, "overlap"),
    (lambda: matching_weights(torch.zeros(3, 3), 1.5), ValueError, "positive_overlap"),
    (lambda: candidate_labels(torch.zeros(2, 4, 3), torch.ones(2, 4), torch.zeros(2, 3), torch.eye(4), 0.05, 0.06),
     TypeError, "candidate_mask"),
    (lambda: candidate_labels(torch.zeros(2, 4, 3), torch.ones(2, 3, dtype=torch.bool), torch.zeros(2, 3),
                              torch.eye(4), 0.05, 0.06), ValueError, "candidate_mask"),
    (lambda: candidate_labels(torch.zeros(3, 4, 3), torch.ones(3, 4, dtype=torch.bool), torch.zeros(2, 3),
                              torch.eye(4), 0.05, 0.06), ValueError, "candidate_points"),
    (lambda: candidate_labels(torch.zeros(2, 4, 3), torch.ones(2, 4, dtype=torch.bool), torch.zeros(2, 3),
                              torch.eye(4), 0.06, 0.05), ValueError, "negative_radius"),
])
def test_bad_inputs(call, exc, match):
    with pytest.raises(exc, match=match):
        call()
