"""Shared helpers of the ONNX Runtime / OpenVINO study of issue 36 (docs/performance.md,
"Other runtimes for the matchers").  Run with the a2pm venv's python, OpenVINO installed
outside the project (``pip install --target DIR openvino==2026.4.1``, then PYTHONPATH=DIR;
the torch.export-based exports need onnxscript the same way) and OMP_WAIT_POLICY=PASSIVE.
Models are loaded exactly as a2pm does (a2pm.point_matchers._models), weights from the
installed packages; graphs and results go to $A2PM_STUDY_DIR (default
scripts/runtime_study/out, ignored by git)."""
from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

torch.set_num_threads(2)
STUDY = Path(os.environ.get("A2PM_STUDY_DIR", Path(__file__).resolve().parent / "out"))
STUDY.mkdir(parents=True, exist_ok=True)
DATA = Path(os.environ.get("A2PM_TEST_DATA",
                           Path(__file__).resolve().parents[3] / "shared" / "data")) / "strecha"
THREADS = 2


def load_image(rel: str, long_side: int = 640, gray: bool = False) -> np.ndarray:
    img = cv2.imread(str(DATA / rel), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if not gray:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    s = long_side / max(h, w)
    return cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)


def first_pair():
    rec = json.loads((DATA / "pairs.jsonl").read_text().splitlines()[0])
    return rec["image0"], rec["image1"]


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """HxW(x3) uint8 -> 1xCxHxW float in [0,1] (as a2pm's image_to_tensor)."""
    x = torch.from_numpy(img).float() / 255.0
    return x[None, None] if x.ndim == 2 else x.permute(2, 0, 1)[None]


def ort_session(path, threads=THREADS, spin=False):
    """spin=False: ORT's worker threads do not busy-wait after a run (by default they spin,
    which steals the 2 cores from the torch code that runs next: DKD/SDDH sampling)."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def ov_compile(model_or_path, threads=THREADS, hint="LATENCY"):
    import openvino as ov
    core = ov.Core()
    model = core.read_model(str(model_or_path)) if isinstance(model_or_path, (str, Path)) else model_or_path
    cfg = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": hint,
           "INFERENCE_PRECISION_HINT": "f32"}   # f32: equal outputs (no bf16 on avx512_bf16 CPUs)
    return core.compile_model(model, "CPU", cfg)


def paired(fns: dict, rounds: int = 9, warmup: int = 2, baseline: str = "torch", also=()):
    """Run the callables interleaved (A B C, A B C, ...) in this process; return per-name
    median seconds, and per-round ratios name/baseline (median)."""
    names = list(fns)
    for _ in range(warmup):
        for n in names:
            fns[n]()
    times = {n: [] for n in names}
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]   # alternate order to cancel drift
        for n in order:
            t = time.perf_counter()
            fns[n]()
            times[n].append(time.perf_counter() - t)
    out = {}
    for n in names:
        d = {"median_s": statistics.median(times[n]), "all_s": [round(t, 4) for t in times[n]]}
        if n != baseline:
            ratios = [a / b for a, b in zip(times[n], times[baseline])]
            d["median_ratio_vs_" + baseline] = statistics.median(ratios)
        for b in also:
            if n != b:
                d["median_ratio_vs_" + b] = statistics.median(a / c for a, c in zip(times[n], times[b]))
        out[n] = d
    return out


def fmt(res: dict) -> str:
    lines = []
    for n, d in res.items():
        rr = "".join(f"  {k[6:]} {v:.3f}" for k, v in d.items() if k.startswith("median_ratio"))
        lines.append(f"  {n:28s} median {d['median_s']*1000:8.1f} ms{rr}")
    return "\n".join(lines)


def save(name: str, obj):
    (STUDY / "results").mkdir(exist_ok=True)
    (STUDY / "results" / f"{name}.json").write_text(json.dumps(obj, indent=1, default=float))


def kp_agreement(ref, out):
    a, b = ref["keypoints"][0], out["keypoints"][0]
    d = torch.cdist(a, b)
    nn = d.min(1)
    within = (nn.values <= 1.0).float().mean().item()
    w01 = (nn.values <= 0.01).float().mean().item()
    maxd = nn.values[nn.values <= 1.0].max().item()
    exact = (nn.values <= 1e-3).float().mean().item()
    same = nn.values <= 1e-3
    ddesc = (ref["descriptors"][0][same] - out["descriptors"][0][nn.indices[same]]).abs().max().item()
    return {"share_within_1px": within, "share_within_0.01px": w01, "max_dist_px_of_those_within_1px": maxd, "share_identical_1e-3px": exact, "max_desc_diff_on_identical": ddesc}
