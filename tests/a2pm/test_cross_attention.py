"""LightGlue's cross-attention by the fused kernel: the package's messages, the same matches."""

import types

import pytest
import torch

from a2pm.image_io import read_image, resize_longer
from a2pm.point_matchers import _models, get_matcher
from a2pm.point_matchers.cross_attention import fused_cross_attention

# (matcher, its LightGlue, cross-attention blocks: LighterGlue 6 layers, ALIKED's LightGlue 9)
MODELS = [("xfeat_lighterglue", lambda: _models.lighterglue("cpu").net, 6),
          ("aliked_lightglue", lambda: _models.aliked_lightglue("cpu"), 9)]


def _blocks(net):
    return [m for m in net.modules() if type(m).__name__ == "CrossBlock"]


@pytest.mark.parametrize("name,net,layers", MODELS)
def test_every_block_is_fused_and_gives_the_package_messages(name, net, layers):
    blocks = _blocks(net())
    assert len(blocks) == layers
    assert all(isinstance(b.__dict__.get("forward"), types.MethodType) for b in blocks)
    dim = blocks[0].to_qk.in_features
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for block in blocks:
            x0 = torch.randn(1, 700, dim, generator=gen)
            x1 = torch.randn(1, 513, dim, generator=gen)
            fused = block(x0, x1)
            package = type(block).forward(block, x0, x1)
            for a, b in zip(fused, package):
                assert a.shape == b.shape
                torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
            # a padded batch (a mask) is left to the package's own forward
            mask = torch.ones(1, 1, 700, 513, dtype=torch.bool)
            for a, b in zip(block(x0, x1, mask), type(block).forward(block, x0, x1, mask)):
                assert torch.equal(a, b)


def test_fusing_twice_or_another_model_changes_only_that_model():
    from kornia.feature.lightglue import CrossBlock
    block = CrossBlock(64, 1)
    assert "forward" not in block.__dict__
    assert fused_cross_attention(torch.nn.Sequential(block)) == 1
    assert fused_cross_attention(torch.nn.Sequential(block)) == 1  # idempotent
    assert "forward" not in CrossBlock(64, 1).__dict__  # the class is untouched


@pytest.mark.parametrize("name", ["xfeat_lighterglue", "aliked_lightglue"])
def test_whole_image_matches_are_the_package_forwards(data_dir, kitti_rows, name):
    """A real KITTI pair: the fused model's matches against the package forward's, the
    same points; confidences within 1e-3 (6-9 layers of float rounding)."""
    row = kitti_rows[0]
    a, _ = resize_longer(read_image(data_dir / "kitti00" / row["image0"]), 640)
    b, _ = resize_longer(read_image(data_dir / "kitti00" / row["image1"]), 640)
    pm = get_matcher(name, {"max_keypoints": 1024})
    f0, f1 = pm.features(a), pm.features(b)
    with torch.inference_mode():
        fused = pm.match_features(f0, f1)
    net = dict((n, m) for n, m, _ in MODELS)[name]()
    saved = {b: b.__dict__.pop("forward") for b in _blocks(net)}
    try:
        with torch.inference_mode():
            package = pm.match_features(f0, f1)
    finally:
        for block, forward in saved.items():
            block.forward = forward
    assert len(package) > 300
    def by_pair(m):
        return {(tuple(p), tuple(q)): c for p, q, c in zip(m.points0, m.points1, m.confidence)}
    fused, package = by_pair(fused), by_pair(package)
    common = fused.keys() & package.keys()
    assert len(common) >= 0.99 * max(len(fused), len(package))
    assert max(abs(fused[k] - package[k]) for k in common) < 1e-3
