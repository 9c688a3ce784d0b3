"""collate_pairs / PairBatch: packed tensors, ordering, round trip, DataLoader use."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pcreg.data import RegistrationPair  # noqa: E402
from pcreg.data.collate import PairBatch, collate_pairs  # noqa: E402
from pcreg.geometry import random_transform  # noqa: E402


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(0)
    out = []
    for b, (n, m) in enumerate([(7, 5), (3, 9), (11, 4)]):
        out.append(RegistrationPair(rng.random((n, 3)), rng.random((m, 3)), random_transform(b), name=f"p{b}",
                                    overlap=0.1 * (b + 1)))
    return out


def test_shapes_dtypes_and_ordering(pairs):
    batch = collate_pairs(pairs)
    assert isinstance(batch, PairBatch) and batch.batch_size == 3
    assert batch.points.shape == (7 + 5 + 3 + 9 + 11 + 4, 3) and batch.points.dtype == torch.float32
    assert batch.lengths.tolist() == [5, 7, 9, 3, 4, 11] and batch.lengths.dtype == torch.int64
    assert batch.T_target_source.shape == (3, 4, 4) and batch.T_target_source.dtype == torch.float64
    assert not batch.T_target_source.isnan().any() and batch.has_pose.all()
    assert batch.names == ("p0", "p1", "p2")
    np.testing.assert_allclose(batch.overlaps.numpy(), [0.1, 0.2, 0.3])
    # [target_0, source_0, target_1, ...]
    np.testing.assert_allclose(batch.points[:5].numpy(), pairs[0].target, rtol=1e-6)
    np.testing.assert_allclose(batch.points[5:12].numpy(), pairs[0].source, rtol=1e-6)
    np.testing.assert_array_equal(batch.T_target_source[2].numpy(), pairs[2].T_target_source)


def test_round_trip(pairs):
    batch = collate_pairs(pairs)
    slices = batch.pair_slices()
    for b, ((target, source), (ts, ss)) in enumerate(zip(batch.split(), slices)):
        np.testing.assert_allclose(target.numpy(), pairs[b].target.astype(np.float32))
        np.testing.assert_allclose(source.numpy(), pairs[b].source.astype(np.float32))
        assert ts.stop == ss.start and target.shape[0] == ts.stop - ts.start
    assert slices[-1][1].stop == batch.points.shape[0]


def test_single_pair_and_to(pairs):
    batch = collate_pairs(pairs[1])
    assert batch.batch_size == 1 and batch.lengths.tolist() == [9, 3]
    moved = batch.to("cpu")
    assert isinstance(moved, PairBatch) and moved.device.type == "cpu" and moved.names == batch.names
    assert torch.equal(moved.points, batch.points)


def test_missing_pose_is_an_error_or_a_flag(pairs):
    bare = RegistrationPair(np.zeros((4, 3)), np.ones((2, 3)), name="bare")
    with pytest.raises(ValueError, match=r"pairs\[1\].*require_pose"):
        collate_pairs([pairs[0], bare])
    batch = collate_pairs([pairs[0], bare], require_pose=False)
    assert batch.has_pose.tolist() == [True, False]
    assert torch.equal(batch.T_target_source[1], torch.eye(4, dtype=torch.float64))
    assert batch.overlaps[1].isnan() and not batch.T_target_source.isnan().any()


def test_dataloader_collate_fn(pairs):
    from torch.utils.data import DataLoader

    loader = DataLoader(pairs, batch_size=2, shuffle=False, collate_fn=collate_pairs)
    batches = list(loader)
    assert [b.batch_size for b in batches] == [2, 1]
    assert batches[1].names == ("p2",)


def test_synthetic_pairs_collate():
    from pcreg.data.synthetic import SyntheticScenes

    ds = SyntheticScenes(2, image_size=(48, 36), random_state=0)
    batch = collate_pairs([ds[0], ds[1]])
    assert batch.lengths.sum().item() == batch.points.shape[0]
    assert batch.lengths[1].item() == ds[0].source.shape[0]


def test_bad_inputs(pairs):
    with pytest.raises(ValueError, match="empty"):
        collate_pairs([])
    with pytest.raises(TypeError, match=r"pairs\[1\]"):
        collate_pairs([pairs[0], np.zeros((3, 3))])
    with pytest.raises(TypeError, match="pairs"):
        collate_pairs(3)
    with pytest.raises(TypeError, match="require_pose must be True or False"):
        collate_pairs(pairs, require_pose="no")
