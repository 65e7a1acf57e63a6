"""ONNX Runtime for MobileSAM (the CPU preset's runtime): outputs within a stated
tolerance of torch on real images, graphs exported once and reused, bad files and
unwritable directories survived."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np
import pytest
import torch

from a2pm.errors import ConfigError
from a2pm.image_io import read_image
from a2pm.segmentation import box_iou, get_segmenter
from a2pm.segmentation.onnx_runtime import OnnxGraph, _export_to

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
IMAGES = [DATA / "rgbd" / "color" / "1.png", DATA / "indoor" / "images" / "00003.png"]

# Tolerances (max absolute difference to torch eager): float32 kernels of the two
# runtimes sum in other orders; measured 1.1e-6 (embedding) and 1.1e-5 (logits).
EMBEDDING_TOL = 1e-4
LOGIT_TOL = 1e-3
IOU_TOL = 1e-4


@pytest.fixture(scope="module")
def runtimes():
    return {r: get_segmenter("mobilesam", {"runtime": r}, device="cpu")
            for r in ("torch", "onnx", "onnx_encoder")}


def _image(path: Path) -> np.ndarray:
    return read_image(path)


def test_cpu_preset_runs_onnx_and_says_so(runtimes):
    assert get_segmenter("mobilesam", device="cpu").conf["runtime"] == "onnx_encoder"
    gen = runtimes["onnx_encoder"].generator()
    assert type(gen.encode).__name__ == "OnnxEncoder"
    assert type(gen.decoder).__name__ == "FastMaskDecoder"  # the decoder by torch
    assert type(runtimes["onnx"].generator().decoder).__name__ == "OnnxDecoder"
    assert get_segmenter("mobilesam", {"preset": "quality"}, device="cpu").conf["runtime"] == "torch"
    # the runtime is part of the settings, hence of the cache key
    a, b = runtimes["torch"], runtimes["onnx"]
    assert a.version != b.version
    img = _image(IMAGES[0])
    assert a.cache_key(img) != b.cache_key(img)


def test_encoder_and_decoder_within_tolerance(runtimes):
    gt, go = runtimes["torch"].generator(), runtimes["onnx"].generator()
    x, scale, _ = gt._input(_image(IMAGES[0])[..., ::-1].copy())
    with torch.inference_mode():
        et, eo = gt.encode(x), go.encode(x)
    assert eo.shape == et.shape == (1, 256, 30, 40)
    assert float((eo - et).abs().max()) <= EMBEDDING_TOL * max(1.0, float(et.abs().max()))
    ctx = gt.decoder.prepare(et, float(gt.input_side))
    rng = np.random.default_rng(0)
    # 21 prompts: a full batch of 16 and a padded one of 5
    pts = torch.as_tensor(rng.uniform([0, 0], [640, 480], (21, 2)), dtype=torch.float32)
    mt, it = gt.decoder.decode(ctx, pts)
    mo, io = go.decoder.decode(ctx, pts)
    assert mo.shape == mt.shape and io.shape == it.shape == (21, 3)
    assert float((mo - mt).abs().max()) <= LOGIT_TOL
    assert float((io - it).abs().max()) <= IOU_TOL
    # the padding of a short batch does not leak into its outputs
    m5, i5 = go.decoder.decode(ctx, pts[16:])
    assert torch.equal(m5, mo[16:]) and torch.equal(i5, io[16:])
    # the graph's token outputs, from which the generator decodes the masks it keeps
    kt, ht, _ = gt.decoder.decode_tokens(ctx, pts, dense=True)
    ko, ho, _ = go.decoder.decode_tokens(ctx, pts)
    assert ko.shape == kt.shape == (21, 1200, 256) and ho.shape == ht.shape == (21, 3, 32)
    assert float((ko - kt).abs().max()) <= LOGIT_TOL and float((ho - ht).abs().max()) <= LOGIT_TOL


@pytest.mark.parametrize("runtime", ["onnx", "onnx_encoder"])
@pytest.mark.parametrize("path", IMAGES, ids=["rgbd", "indoor"])
def test_boxes_equal_torch(runtimes, path, runtime):
    img = _image(path)
    st, so = runtimes["torch"].segment(img), runtimes[runtime].segment(img)
    assert len(st) >= 10
    assert abs(len(st) - len(so)) <= max(1, len(st) // 20)
    iou = box_iou(st.boxes, so.boxes)
    # every box has a twin in the other runtime's answer (a mask pixel at the threshold
    # may flip: a box edge moves by one 8 px mask cell at most)
    assert (iou.max(axis=1) >= 0.9).mean() >= 0.95 and (iou.max(axis=0) >= 0.9).mean() >= 0.95
    if len(st) == len(so):
        assert np.abs(np.sort(st.scores) - np.sort(so.scores)).max() <= 1e-3


def _tiny_graph(directory: Path, key: str = "k") -> OnnxGraph:
    torch.manual_seed(0)
    m = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.LayerNorm(8)).eval()
    g = OnnxGraph("tiny", key, _export_to(m, (torch.zeros(3, 4),), ["x"], ["y"]), ["x"], directory)
    g.reference = m
    return g


def _check(g: OnnxGraph) -> None:
    x = np.random.default_rng(1).normal(size=(3, 4)).astype(np.float32)
    (y,) = g.run(x)
    with torch.no_grad():
        ref = g.reference(torch.from_numpy(x)).numpy()
    assert np.abs(y - ref).max() <= 1e-5


def test_graph_exported_once_then_found(tmp_path):
    g = _tiny_graph(tmp_path)
    _check(g)
    assert g.exported and g.path.is_file()
    assert stat.S_IMODE(g.path.stat().st_mode) == 0o644  # other users' workers can read it
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    mtime = g.path.stat().st_mtime_ns
    again = _tiny_graph(tmp_path)
    _check(again)
    assert not again.exported and g.path.stat().st_mtime_ns == mtime
    other = _tiny_graph(tmp_path, key="other weights")
    assert other.path != g.path


def test_a_session_per_thread_count(tmp_path):
    g = _tiny_graph(tmp_path)
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            _check(g)
    finally:
        torch.set_num_threads(before)
    assert sorted(g._sessions) == [1, 2]
    assert g._sessions[1].get_session_options().intra_op_num_threads == 1


def test_damaged_file_is_exported_again(tmp_path):
    g = _tiny_graph(tmp_path)
    g.path.parent.mkdir(parents=True, exist_ok=True)
    g.path.write_bytes(b"half a graph")
    _check(g)
    assert g.exported and g.path.read_bytes() != b"half a graph"


def test_unwritable_directory_keeps_the_graph_in_memory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    g = _tiny_graph(blocker / "onnx")
    _check(g)
    assert g.exported and isinstance(g._model, bytes) and not (blocker / "onnx").exists()


def test_bad_runtime_is_a_config_error():
    with pytest.raises(ConfigError) as err:
        get_segmenter("mobilesam", {"runtime": "tensorrt"}, device="cpu")
    assert err.value.field == "runtime" and "'torch', 'onnx' or 'onnx_encoder'" in str(err.value)


def test_onnx_dir_follows_the_environment(tmp_path, monkeypatch):
    from a2pm.segmentation.onnx_runtime import onnx_dir

    monkeypatch.setenv("A2PM_ONNX_DIR", str(tmp_path / "graphs"))
    assert onnx_dir() == tmp_path / "graphs"
    monkeypatch.delenv("A2PM_ONNX_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert onnx_dir() == tmp_path / "a2pm-onnx"
