"""Does loading/running ORT or OpenVINO in the same process slow eager torch (thread pools spinning)?
Times torch LightGlue (aliked, no pruning, 1024 kpts, random features) alone, then after an ORT run, then after an OV run."""
import time, statistics, torch, numpy as np, sys
from common import *
from lg_export import load, example_inputs, FixedDepth
lg, mod = load("aliked")
net = FixedDepth(lg, mod).eval()
x = example_inputs(1024, 1024)
def t_torch(k=4):
    ts = []
    for _ in range(k):
        t = time.perf_counter()
        with torch.inference_mode(): net(*x)
        ts.append(time.perf_counter() - t)
    return round(statistics.median(ts), 3)
print("torch alone", t_torch(), t_torch())
feeds = dict(zip(["kpts0","kpts1","desc0","desc1","size0","size1","threshold"], [a.numpy() for a in x]))
s = ort_session(STUDY / "lg_aliked_fused_op18.onnx")
for _ in range(3): s.run(None, feeds)
print("torch after ORT runs", t_torch())
for _ in range(2):
    s.run(None, feeds); print("torch right after an ORT run", t_torch(1))
if "ov" in sys.argv:
    c = ov_compile(STUDY / "lg_aliked_fused_op18.onnx"); r = c.create_infer_request()
    for _ in range(2):
        r.infer(feeds); print("torch right after an OV run", t_torch(1))
    time.sleep(2); print("torch 2 s after OV", t_torch(1))
print("torch again", t_torch())
