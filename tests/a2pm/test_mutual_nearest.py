"""Mutual nearest neighbours of XFeat descriptors: the CPU's row blocks against the definition."""

import pytest
import torch
import torch.nn.functional as F

from a2pm.point_matchers import xfeat


def brute_force(desc0, desc1, min_sim=-1.0):
    sim = desc0 @ desc1.t()
    best01, best10 = sim.argmax(dim=1), sim.argmax(dim=0)
    idx0 = torch.arange(len(desc0))
    sim01 = sim[idx0, best01]
    keep = (best10[best01] == idx0) & (sim01 > min_sim)
    return idx0[keep], best01[keep], sim01[keep]


@pytest.mark.parametrize("rows", [512, 97, 1])  # one block; blocks with a short last one; rows
@pytest.mark.parametrize("min_sim", [-1.0, 0.5])
def test_blocks_give_the_definition_ties_included(monkeypatch, rows, min_sim):
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(300, 64, generator=g), dim=1)
    b = F.normalize(torch.cat([a[:150] + 0.1 * torch.randn(150, 64, generator=g),
                               torch.randn(200, 64, generator=g)]), dim=1)
    # exact ties: a repeated row of a (two rows want the same column; the first wins) and
    # a repeated row of b (a row's best column is the first of two)
    a = torch.cat([a, a[10:11], a[200:201]])
    b = torch.cat([b[:40], b[20:21], b[40:]])
    monkeypatch.setattr(xfeat, "_CPU_BLOCK_ROWS", rows)
    got = xfeat.mutual_nearest(a, b, min_sim)
    ref = brute_force(a, b, min_sim)
    assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
    if rows > 1:  # the same matrix product, the same bits
        assert torch.equal(got[2], ref[2])
    else:  # one row at a time is a matrix-vector product: other rounding
        torch.testing.assert_close(got[2], ref[2], atol=1e-6, rtol=1e-6)
    assert len(got[0]) > 100  # the planted neighbours are there
    assert 300 not in got[0].tolist()  # the second copy of row 10 lost its column


def test_empty_sides_give_no_matches():
    a = F.normalize(torch.randn(5, 64), dim=1)
    for d0, d1 in ((a[:0], a), (a, a[:0])):
        i0, i1, sim = xfeat.mutual_nearest(d0, d1)
        assert len(i0) == len(i1) == len(sim) == 0
