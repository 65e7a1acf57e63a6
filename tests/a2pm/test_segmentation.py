"""Segmentation: real MobileSAM on real images, user checkpoints on tiny random models."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from a2pm.errors import ConfigError, DataError, InputError, ModelError
from a2pm.image_io import read_image
from a2pm.segmentation import (Segmentation, box_iou, box_nms, box_recall, component_boxes,
                               get_segmenter)
from a2pm.segmentation.decoder import FastMaskDecoder, PromptTokens
from a2pm.segmentation.encoder import embedding_shape, encode_tinyvit
from a2pm.segmentation.generator import coarse_to_fine, point_grid
from a2pm.segmentation.models import build_sam_vit, load_mobilesam, mobilesam_checkpoint

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
KITTI = DATA / "kitti00" / "image_0" / "000000.png"
RGBD = DATA / "rgbd" / "color" / "1.png"
CHEAP = {"points_per_side": 4}  # a 4x4 grid: real model, a fraction of the cost


@pytest.fixture(scope="module")
def mobilesam():
    return get_segmenter("mobilesam", device="cpu")


@pytest.fixture(scope="module")
def cheap():
    return get_segmenter("mobilesam", CHEAP, device="cpu")


@pytest.fixture(scope="module")
def rgbd():
    return read_image(RGBD)


@pytest.fixture(scope="module")
def rgbd_seg(cheap, rgbd):
    return cheap.segment(rgbd)


# --------------------------------------------------------------------- real model, real images
def test_real_image_gives_boxes_in_original_pixels(mobilesam):
    image = read_image(KITTI)
    assert image.shape[:2] == (376, 1241)
    seg = mobilesam.segment(image)
    assert isinstance(seg, Segmentation)
    assert seg.image_size == (1241, 376)
    assert seg.boxes.dtype == np.float64 and seg.boxes.shape[1] == 4
    assert len(seg) >= 5
    b = seg.boxes
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 1] >= 0)
    assert np.all(b[:, 2] <= 1241) and np.all(b[:, 3] <= 376)
    assert np.all(b[:, 2] > b[:, 0]) and np.all(b[:, 3] > b[:, 1])
    assert b[:, 2].max() > 900  # in original pixels, not the 640x480 frame
    # components under 900 px^2 at 640x480 are dropped
    frame_area = (b[:, 2] - b[:, 0]) * 640 / 1241 * (b[:, 3] - b[:, 1]) * 480 / 376
    assert frame_area.min() >= 900 - 1e-6
    assert seg.scores.shape == (len(seg),) and np.all(seg.scores > 0.5)
    # box NMS: no two kept boxes overlap more than the threshold
    iou = box_iou(b, b) - np.eye(len(b))
    assert iou.max() <= mobilesam.conf["box_nms_iou"] + 1e-9


def test_deterministic(cheap, rgbd, rgbd_seg):
    a, b = rgbd_seg, cheap.segment(rgbd)
    assert len(a) > 0
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_large_image_is_resized_and_boxes_scaled_back(cheap, rgbd, rgbd_seg):
    big = np.repeat(np.repeat(rgbd, 5, axis=0), 5, axis=1)  # 3200x2400: the same 640x480 frame
    small, large = rgbd_seg, cheap.segment(big)
    assert large.image_size == (3200, 2400)
    np.testing.assert_allclose(large.boxes, small.boxes * 5)


def test_blank_and_tiny_images_give_well_formed_empty_results(mobilesam):
    for image in (np.zeros((480, 640, 3), np.uint8), np.full((300, 200), 200, np.uint8),
                  np.zeros((1, 1), np.uint8), np.full((1, 1, 3), 7, np.uint8)):
        seg = mobilesam.segment(image)
        assert seg.boxes.shape == (0, 4) and seg.scores.shape == (0,)
        assert seg.image_size == (image.shape[1], image.shape[0])


def test_whole_image_mask_is_not_a_candidate(cheap):
    # a uniform image with one pixel of noise runs the model; its whole-image mask is dropped
    image = np.full((480, 640, 3), 90, np.uint8)
    image[240, 320] = 91
    image[0, 0] = 89
    seg = cheap.segment(image)
    area = (seg.boxes[:, 2] - seg.boxes[:, 0]) * (seg.boxes[:, 3] - seg.boxes[:, 1])
    assert np.all(area < 0.95 * 640 * 480)


def test_pixel_limit(mobilesam):
    huge = np.zeros((7100, 7100), np.uint8)  # 50.4 MP > the default 50 MP
    with pytest.raises(InputError, match="max_pixels"):
        mobilesam.segment(huge)
    small_limit = get_segmenter("mobilesam", {"max_pixels": 1000}, device="cpu")
    with pytest.raises(InputError, match="1000"):
        small_limit.segment(np.zeros((40, 40, 3), np.uint8))


def test_bad_images():
    seg = get_segmenter("mobilesam", device="cpu")
    for bad in (np.zeros((0, 5), np.uint8), np.zeros((4, 4, 2), np.uint8), "image.png"):
        with pytest.raises(InputError):
            seg.segment(bad)


# --------------------------------------------------------------------- the rearranged model
def test_fast_decoder_matches_stock_decoder():
    sam = load_mobilesam(torch.device("cpu"))
    torch.manual_seed(0)
    emb = torch.randn(1, 256, 64, 64)
    pts = torch.tensor([[100.0, 120.0], [512.0, 400.0], [900.0, 700.0], [20.0, 1000.0]])
    with torch.inference_mode():
        sparse, dense = sam.prompt_encoder(points=(pts[:, None], torch.ones(4, 1)), boxes=None,
                                           masks=None)
        stock, stock_iou = sam.mask_decoder(image_embeddings=emb,
                                            image_pe=sam.prompt_encoder.get_dense_pe(),
                                            sparse_prompt_embeddings=sparse,
                                            dense_prompt_embeddings=dense, multimask_output=True)
        dec = FastMaskDecoder(sam, mask_stride=4)
        ours, ours_iou = dec.decode(dec.prepare(emb, 1024.0), pts)
        coarse, _ = FastMaskDecoder(sam, mask_stride=8).decode(dec.prepare(emb, 1024.0), pts)
    assert ours.shape == stock.shape == (4, 3, 256, 256)
    torch.testing.assert_close(ours, stock, atol=2e-3, rtol=1e-4)
    torch.testing.assert_close(ours_iou, stock_iou, atol=1e-5, rtol=1e-4)
    assert coarse.shape == (4, 3, 128, 128)
    # the coarse masks agree with the fine ones on most cells
    fine = torch.nn.functional.avg_pool2d(ours, 2) > 0
    assert ((coarse > 0) == fine).float().mean() > 0.95
    with pytest.raises(ValueError):
        FastMaskDecoder(sam, mask_stride=5)


def test_masks_of_a_subset_of_prompts_equal_those_of_the_whole_batch():
    """The generator decodes masks only for the prompts its IoU gate passes."""
    sam = load_mobilesam(torch.device("cpu"))
    torch.manual_seed(1)
    emb = torch.randn(1, 256, 30, 40)
    pts = torch.rand(12, 2) * torch.tensor([640.0, 480.0])
    dec = FastMaskDecoder(sam, mask_stride=8)
    with torch.inference_mode():
        ctx = dec.prepare(emb, 640.0)
        masks, iou = dec.decode(ctx, pts)
        keys, hyper, iou2 = dec.decode_tokens(ctx, pts)
        rows = torch.tensor([1, 4, 5, 11])
        some = dec.masks(keys[rows], hyper[rows], ctx.grid)
    assert masks.shape == (12, 3, 60, 80)
    assert torch.equal(iou, iou2)
    torch.testing.assert_close(some, masks[rows], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(masks[0], masks[1])  # the prompts do give different masks


@pytest.mark.parametrize("stride", [4, 8, 16])
def test_masks_from_the_factored_tokens_equal_those_from_the_dense_tokens(stride):
    """The generator's masks come from the block outputs' factors (PromptTokens), never
    from the (prompts, N, 256) image tokens; both must give the same logits."""
    sam = load_mobilesam(torch.device("cpu"))
    torch.manual_seed(2)
    emb = torch.randn(1, 256, 30, 40)
    pts = torch.rand(6, 2) * torch.tensor([640.0, 480.0])
    dec = FastMaskDecoder(sam, mask_stride=stride)
    with torch.inference_mode():
        ctx = dec.prepare(emb, 640.0)
        factored, hyper, iou = dec.decode_tokens(ctx, pts)
        dense, hyper_d, iou_d = dec.decode_tokens(ctx, pts, dense=True)
        assert isinstance(factored, PromptTokens) and len(factored) == 6
        assert dense.shape == (6, 1200, 256)
        ours, ref = dec.masks(factored, hyper, ctx.grid), dec.masks(dense, hyper_d, ctx.grid)
    assert torch.equal(iou, iou_d) and torch.equal(hyper, hyper_d)
    assert ours.shape == ref.shape == (6, 3, 30 * 16 // stride, 40 * 16 // stride)
    torch.testing.assert_close(ours, ref, atol=1e-3, rtol=1e-4)
    assert ((ours > 0) == (ref > 0)).float().mean() > 0.999


def test_encoder_at_any_size():
    sam = load_mobilesam(torch.device("cpu"))
    assert embedding_shape(480, 640) == (30, 40)
    with torch.inference_mode():
        out = encode_tinyvit(sam.image_encoder, torch.zeros(1, 3, 96, 160))
    assert out.shape == (1, 256, *embedding_shape(96, 160)) == (1, 256, 6, 10)


@pytest.mark.slow
def test_encoder_matches_stock_at_1024():
    sam = load_mobilesam(torch.device("cpu"))
    torch.manual_seed(0)
    x = torch.randn(1, 3, 1024, 1024)
    with torch.inference_mode():
        torch.testing.assert_close(encode_tinyvit(sam.image_encoder, x), sam.image_encoder(x))


# --------------------------------------------------------------------- settings
def test_settings_presets_and_versions():
    seg = get_segmenter("mobilesam", device="cpu")
    assert seg.conf["preset"] == "fast"
    quality = get_segmenter("mobilesam", {"preset": "quality"}, device="cpu")
    assert quality.conf["points_per_side"] == 32 and quality.conf["encoder_side"] == 1024
    tuned = get_segmenter("mobilesam", {"points_per_side": 12}, device="cpu")
    assert tuned.conf["points_per_side"] == 12 and tuned.conf["preset"] == "fast"
    assert len({seg.version, quality.version, tuned.version}) == 3
    assert seg.version == get_segmenter("mobilesam", device="cpu").version
    info = seg.describe()
    assert {"name", "version", "model", "settings", "device"} <= set(info)
    assert info["model"].startswith("mobile_sam.pt:")
    json.dumps(info)
    with pytest.raises(ConfigError, match="points_per_sid"):
        get_segmenter("mobilesam", {"points_per_sid": 8})
    with pytest.raises(ConfigError, match="preset"):
        get_segmenter("mobilesam", {"preset": "turbo"})
    with pytest.raises(ConfigError, match="allowed: mobilesam, sam, sam2"):
        get_segmenter("sam3")
    for bad in ({"mask_stride": 5}, {"pred_iou_thresh": 1.5}, {"points_per_side": 0},
                {"encoder_side": 650}, {"size": [640]}):
        with pytest.raises(ConfigError):
            get_segmenter("mobilesam", bad, device="cpu")


def test_cpu_presets_name_their_settings():
    from a2pm.segmentation.mobilesam import BALANCED, FAST_CHANGE, MobileSamSegmenter
    default = get_segmenter("mobilesam", device="cpu")
    assert default.conf["preset"] == "fast"
    for key, value in {**BALANCED, **FAST_CHANGE}.items():  # the default is what the conf says
        assert default.conf[key] == value, key
    assert set(MobileSamSegmenter.presets) == {"fast", "balanced", "quality"}
    balanced = get_segmenter("mobilesam", {"preset": "balanced"}, device="cpu")
    assert balanced.conf["points_per_side"] == 16 and balanced.conf["runtime"] == "onnx_encoder"
    assert FAST_CHANGE and all(default.conf[k] != balanced.conf[k] for k in FAST_CHANGE)
    assert default.version != balanced.version  # not one cache entry for both
    quality = get_segmenter("mobilesam", {"preset": "quality"}, device="cpu")
    assert quality.conf["points_per_side"] == 32
    # a setting over a preset wins over it
    assert get_segmenter("mobilesam", {"preset": "balanced", "points_per_side": 10},
                         device="cpu").conf["points_per_side"] == 10
    for bad in ("Fast", "", "turbo"):
        with pytest.raises(ConfigError, match="fast, balanced, quality") as err:
            get_segmenter("mobilesam", {"preset": bad}, device="cpu")
        assert err.value.field == "preset"


def test_bench_table_rows_name_their_settings():
    from a2pm.bench.segment import VARIANTS, variant_conf
    default = get_segmenter("mobilesam", device="cpu").settings
    assert variant_conf(default, {"preset": "balanced"}) == {"preset": "balanced"}
    row = variant_conf(default, {"points_per_side": 12})
    assert row == {**default, "points_per_side": 12} and default["points_per_side"] == 8
    # every row builds, and the one that repeats the default resolves to its settings
    same = [label for label, o in VARIANTS
            if get_segmenter("mobilesam", variant_conf(default, o), device="cpu").settings
            == default]
    assert same == ["grid 8x8"]


def test_segmentation_record():
    boxes = np.array([[0, 0, 10, 10]], float)
    seg = Segmentation(boxes, np.array([0.9]), (20, 30))
    assert seg.boxes.dtype == np.float64 and not seg.boxes.flags.writeable
    assert boxes.flags.writeable  # the caller's array is left alone
    assert seg == Segmentation(boxes, [0.9], (20, 30)) and seg != Segmentation(boxes, [0.8], (20, 30))
    assert seg.to_dict() == {"boxes": [[0.0, 0.0, 10.0, 10.0]], "scores": [0.9],
                             "image_size": [20, 30]}
    with pytest.raises(InputError):
        Segmentation(np.zeros((2, 4)), np.zeros(1), (5, 5))


# --------------------------------------------------------------------- boxes
def test_component_boxes_are_8_connected_and_filtered():
    mask = np.zeros((60, 80), np.uint8)
    mask[10:20, 10:20] = 1
    mask[20:30, 20:30] = 1      # touches the first block at a corner only: 8-connected
    mask[40:42, 60:62] = 1      # 4 cells
    boxes = component_boxes(mask, min_area=16)
    np.testing.assert_array_equal(boxes, [[10, 10, 30, 30]])
    scaled = component_boxes(mask, min_area=16 * 16, scale=(4.0, 4.0))  # 4 cells = 64 px^2
    np.testing.assert_array_equal(scaled, [[40, 40, 120, 120]])
    assert component_boxes(np.zeros((5, 5)), 0).shape == (0, 4)


def test_box_nms_and_recall():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 11], [20, 20, 30, 30]], float)
    keep = box_nms(boxes, np.array([0.5, 0.9, 0.1]), 0.7)
    assert keep.tolist() == [1, 2]
    assert box_recall(boxes, boxes[[1]]) == pytest.approx(2 / 3)
    assert box_recall(np.zeros((0, 4)), boxes) == 1.0
    assert box_recall(boxes, np.zeros((0, 4))) == 0.0


def test_point_grid_rounds_cover_the_grid_once():
    rounds = coarse_to_fine(16, 2)
    assert len(rounds) == 2 and len(rounds[0]) == 64
    assert sorted(np.concatenate(rounds).tolist()) == list(range(256))
    grid = point_grid(4)
    assert grid.shape == (16, 2) and grid.min() == pytest.approx(0.125)


# --------------------------------------------------------------------- user checkpoints
def _tiny_sam() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_sam_vit(encoder_embed_dim=16, encoder_depth=2, encoder_num_heads=2,
                         encoder_global_attn_indexes=[1])


@pytest.fixture(scope="module")
def tiny_sam_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sam") / "tiny_sam.pth"
    torch.save(_tiny_sam().state_dict(), path)
    return path


def test_sam_loads_a_user_checkpoint(tiny_sam_file):
    seg = get_segmenter("sam", {"checkpoint": str(tiny_sam_file), "points_per_side": 2},
                        device="cpu")
    out = seg.segment(np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    assert out.boxes.shape[1] == 4 and out.image_size == (64, 48)
    assert np.all(out.boxes[:, 2] <= 64) and np.all(out.boxes[:, 3] <= 48)
    assert seg.describe()["model"].startswith("auto:tiny_sam.pth:")


def test_sam_checkpoint_errors(tiny_sam_file, tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(ModelError, match=f"SAM.*not found: {missing}"):
        get_segmenter("sam", {"checkpoint": str(missing)}, device="cpu").segment(
            np.zeros((8, 8, 3), np.uint8) + np.arange(8, dtype=np.uint8)[:, None, None])
    with pytest.raises(ModelError, match="needs a checkpoint"):
        get_segmenter("sam", device="cpu")
    mobile = mobilesam_checkpoint()
    with pytest.raises(ModelError, match=rf"{mobile} is not a SAM ViT.*MobileSAM"):
        get_segmenter("sam", {"checkpoint": str(mobile)}, device="cpu").generator()
    with pytest.raises(ModelError, match=rf"{tiny_sam_file} is not a SAM vit_b checkpoint"):
        get_segmenter("sam", {"checkpoint": str(tiny_sam_file), "variant": "vit_b"},
                      device="cpu").generator()
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match=rf"cannot read {junk} as a SAM"):
        get_segmenter("sam", {"checkpoint": str(junk)}, device="cpu").generator()
    with pytest.raises(ModelError, match=rf"{tiny_sam_file} is not a MobileSAM"):
        get_segmenter("mobilesam", {"checkpoint": str(tiny_sam_file)}, device="cpu").generator()


TINY_SAM2 = """
model:
  _target_: sam2.modeling.sam2_base.SAM2Base
  image_encoder:
    _target_: sam2.modeling.backbones.image_encoder.ImageEncoder
    scalp: 1
    trunk:
      _target_: sam2.modeling.backbones.hieradet.Hiera
      embed_dim: 8
      num_heads: 1
      stages: [1, 1, 2, 1]
      global_att_blocks: [3]
      window_pos_embed_bkg_spatial_size: [7, 7]
      window_spec: [8, 4, 4, 4]
    neck:
      _target_: sam2.modeling.backbones.image_encoder.FpnNeck
      position_encoding:
        _target_: sam2.modeling.position_encoding.PositionEmbeddingSine
        num_pos_feats: 32
        normalize: true
        temperature: 10000
      d_model: 32
      backbone_channel_list: [64, 32, 16, 8]
      fpn_top_down_levels: [2, 3]
      fpn_interp_model: nearest
  memory_attention:
    _target_: sam2.modeling.memory_attention.MemoryAttention
    d_model: 32
    pos_enc_at_input: true
    layer:
      _target_: sam2.modeling.memory_attention.MemoryAttentionLayer
      activation: relu
      dim_feedforward: 32
      dropout: 0.0
      pos_enc_at_attn: false
      self_attention:
        _target_: sam2.modeling.sam.transformer.RoPEAttention
        rope_theta: 10000.0
        feat_sizes: [32, 32]
        embedding_dim: 32
        num_heads: 1
        downsample_rate: 1
        dropout: 0.0
      d_model: 32
      pos_enc_at_cross_attn_keys: true
      pos_enc_at_cross_attn_queries: false
      cross_attention:
        _target_: sam2.modeling.sam.transformer.RoPEAttention
        rope_theta: 10000.0
        feat_sizes: [32, 32]
        rope_k_repeat: true
        embedding_dim: 32
        num_heads: 1
        downsample_rate: 1
        dropout: 0.0
        kv_in_dim: 16
    num_layers: 1
  memory_encoder:
    _target_: sam2.modeling.memory_encoder.MemoryEncoder
    out_dim: 16
    in_dim: 32
    position_encoding:
      _target_: sam2.modeling.position_encoding.PositionEmbeddingSine
      num_pos_feats: 16
      normalize: true
      temperature: 10000
    mask_downsampler:
      _target_: sam2.modeling.memory_encoder.MaskDownSampler
      kernel_size: 3
      stride: 2
      padding: 1
      embed_dim: 32
    fuser:
      _target_: sam2.modeling.memory_encoder.Fuser
      layer:
        _target_: sam2.modeling.memory_encoder.CXBlock
        dim: 32
        kernel_size: 7
        padding: 3
        layer_scale_init_value: 1e-6
        use_dwconv: true
      num_layers: 1
  num_maskmem: 2
  image_size: 1024
  use_high_res_features_in_sam: true
  multimask_output_in_sam: true
  iou_prediction_use_sigmoid: true
  pred_obj_scores: true
  pred_obj_scores_mlp: true
  fixed_no_obj_ptr: true
  use_obj_ptrs_in_encoder: true
  use_mlp_for_obj_ptr_proj: true
"""


@pytest.fixture(scope="module")
def tiny_sam2(tmp_path_factory):
    from hydra.utils import instantiate

    from a2pm.segmentation.models import _sam2_config

    folder = tmp_path_factory.mktemp("sam2")
    config = folder / "tiny_sam2.yaml"
    config.write_text(TINY_SAM2)
    torch.manual_seed(0)
    model = instantiate(_sam2_config(str(config))[0], _recursive_=True)
    path = folder / "tiny_sam2.pt"
    torch.save({"model": model.state_dict()}, path)
    return config, path


def test_sam2_loads_a_user_checkpoint(tiny_sam2, rgbd):
    config, path = tiny_sam2
    seg = get_segmenter("sam2", {"checkpoint": str(path), "config": str(config),
                                 "points_per_side": 2}, device="cpu")
    out = seg.segment(rgbd)
    assert out.boxes.shape[1] == 4 and out.image_size == (640, 480)


def test_sam2_checkpoint_errors(tiny_sam2, tiny_sam_file, tmp_path):
    config, _ = tiny_sam2
    missing = tmp_path / "missing.pt"
    with pytest.raises(ModelError, match=rf"SAM2.*not found: {missing}"):
        get_segmenter("sam2", {"checkpoint": str(missing), "config": str(config)},
                      device="cpu")._generator()
    with pytest.raises(ModelError, match=rf"{tiny_sam_file} is not a SAM2 .*SAM ViT"):
        get_segmenter("sam2", {"checkpoint": str(tiny_sam_file), "config": str(config)},
                      device="cpu")._generator()
    with pytest.raises(ConfigError, match="SAM2 config not found"):
        get_segmenter("sam2", {"checkpoint": str(tiny_sam_file), "config": "hiera_xxl"},
                      device="cpu")._generator()
    with pytest.raises(ModelError, match="needs a checkpoint"):
        get_segmenter("sam2", device="cpu")


# --------------------------------------------------------------------- command line, bench
def _parser():
    from a2pm.segmentation import cli

    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    bench = commands.add_parser("bench").add_subparsers(dest="bench", required=True)
    cli.register(commands, bench)
    return parser


def test_areas_command_draws_the_graph(tmp_path, capsys):
    viz, out = tmp_path / "areas.png", tmp_path / "areas.json"
    args = _parser().parse_args(["areas", str(RGBD), "--viz", str(viz), "--json", str(out),
                                 "--set", "points_per_side=4", "--device", "cpu"])
    assert args.func(args) == 0
    picture = cv2.imread(str(viz))
    assert picture is not None and picture.shape[1] > 640
    data = json.loads(out.read_text())
    assert data["graph"]["nodes"][-1]["origin"] == "root"
    assert data["segmenter"]["settings"]["points_per_side"] == 4
    assert "nodes + root" in capsys.readouterr().out


def test_areas_command_reuses_cached_segmentations(tmp_path, capsys):
    argv = ["areas", str(RGBD), "--set", "points_per_side=4", "--device", "cpu",
            "--cache", str(tmp_path / "cache")]
    for expect_cached in (False, True):
        args = _parser().parse_args(argv)
        assert args.func(args) == 0
        assert ("cached)" in capsys.readouterr().out) == expect_cached


def test_segmentations_go_through_the_content_cache(tmp_path, rgbd_seg, cheap, rgbd):
    from a2pm.cache import Cache

    key = cheap.cache_key(rgbd)
    assert key != get_segmenter("mobilesam", {"points_per_side": 5}, device="cpu").cache_key(rgbd)
    with Cache(tmp_path) as cache:
        cache.set(key, rgbd_seg)
    with Cache(tmp_path) as cache:
        back, hit = cache.get_or_compute(key, lambda: pytest.fail("recomputed"))
    assert hit and isinstance(back, Segmentation) and back == rgbd_seg


def test_areas_of_a_blank_image_is_just_the_root(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((64, 64, 3), np.uint8))
    out = tmp_path / "g.json"
    args = _parser().parse_args(["areas", str(blank), "--json", str(out), "--viz",
                                 str(tmp_path / "b.png"), "--device", "cpu"])
    assert args.func(args) == 0
    nodes = json.loads(out.read_text())["graph"]["nodes"]
    assert len(nodes) == 1 and nodes[0]["origin"] == "root"
    with pytest.raises(ConfigError):
        bad = _parser().parse_args(["areas", str(blank), "--viz", str(tmp_path / "b.txt")])
        bad.func(bad)


def test_bench_reports_the_json_keys(tmp_path, rgbd):
    from a2pm.bench.segment import (find_images, frame_image, reference_key,
                                    run_segment_bench)
    from a2pm.bench.segment_reference import ReferenceCache

    assert len(find_images(DATA / "rgbd")) == 5
    with pytest.raises(DataError):
        find_images(tmp_path)
    # a pre-filled reference cache stands in for the stock generator's 78 s per image
    cache_file = tmp_path / "ref.json"
    seg = get_segmenter("mobilesam", CHEAP, device="cpu")
    cache = ReferenceCache(cache_file)
    cache.put(reference_key(frame_image(rgbd, (640, 480)), seg),
              np.array([[0.0, 0.0, 100.0, 100.0]]), 78.0, 150.0)
    report = run_segment_bench(DATA / "rgbd", limit=1, reference_cache=cache_file, table=False,
                               device="cpu", conf=CHEAP)
    assert {"seconds_per_image", "stock_seconds_per_image", "speedup", "box_recall", "grid",
            "n_images"} <= set(report)
    assert report["n_images"] == 1 and report["stock_seconds_per_image"] == 78.0
    assert report["speedup"] == pytest.approx(78.0 / report["seconds_per_image"])
    assert report["grid"] == 4 and 0.0 <= report["box_recall"] <= 1.0
    assert report["stock_cpu_seconds_per_image"] == 150.0 and report["stock_from_cache"] == 1
    json.dumps(report)
