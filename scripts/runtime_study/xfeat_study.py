"""XFeat: export model.net (1x1xHxW gray, H/W multiples of 32 -> feats, keypoint logits, heatmap)
to ONNX (dynamic H/W) and OpenVINO, then paired timing + agreement, dense net alone and the full
detectAndCompute (top 4096, threshold 0.05) with the net in the runtime and the rest in torch.
usage: python xfeat_study.py [export] [bench] [--rounds R]"""
import sys
import types

import numpy as np
import torch

from common import *
from a2pm.point_matchers import _models

ROUNDS = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 11
torch.set_grad_enabled(False)
model = _models.xfeat("cpu")
net = model.net.eval()
ONNX = STUDY / "xfeat_net_op18.onnx"

if "export" in sys.argv:
    x = torch.rand(1, 1, 416, 640)
    with torch.no_grad():
        # the legacy (TorchScript) exporter fails on _unfold2d with a dynamic size
        # ("ONNX export of operator Unfold, input size not accessible"): torch.export-based one
        H, W = torch.export.Dim("H32", min=2, max=256), torch.export.Dim("W32", min=2, max=256)
        prog = torch.onnx.export(net, (x,), dynamo=True, opset_version=18, input_names=["image"],
                                 output_names=["feats", "keypoints", "heatmap"],
                                 dynamic_shapes=({2: 32 * H, 3: 32 * W},))
        prog.optimize()
        prog.save(str(ONNX))
    print("exported", ONNX)

if "bench" in sys.argv:
    sess = ort_session(ONNX)
    ovc = ov_compile(ONNX)
    req = ovc.create_infer_request()

    def ort_net(x):
        return tuple(torch.from_numpy(a) for a in sess.run(None, {"image": x.numpy()}))

    def ov_net(x):
        r = req.infer([x.numpy()])
        return tuple(torch.from_numpy(r[o].copy()) for o in ovc.outputs)

    def with_net(fn):
        """model.detectAndCompute with model.net replaced by the runtime."""
        def run(x):
            del model._modules["net"]
            model.__dict__["net"] = fn
            try:
                return model.detectAndCompute(x, top_k=4096, detection_threshold=0.05)[0]
            finally:
                del model.__dict__["net"]
                model._modules["net"] = net
        return run

    def torch_full(x):
        return model.detectAndCompute(x, top_k=4096, detection_threshold=0.05)[0]

    i0, _ = first_pair()
    results = {}
    for name, img in (("640x427", load_image(i0, gray=True)), ("640x640", load_image(i0, 960, gray=True)[:640, 160:800])):
        x = to_tensor(img)
        xp, _, _ = model.preprocess_tensor(x)     # the net's input (sides cut to multiples of 32)
        with torch.inference_mode():
            ref = net(xp)
            ref_full = torch_full(x)
        agree = {}
        for rt, fn in (("ort", ort_net), ("ov", ov_net)):
            out = fn(xp)
            full = with_net(fn)(x)
            a, b = ref_full["keypoints"], full["keypoints"]
            d = torch.cdist(a, b).min(1).values if len(b) else torch.full((len(a),), 1e9)
            same = d <= 1e-3
            agree[rt] = {**{f"max_abs_{k}": (o - r).abs().max().item() for k, o, r in zip(("feats", "kpt_logits", "heatmap"), out, ref)},
                         "n_kpts": len(b), "n_kpts_torch": len(a), "share_within_1px": (d <= 1).float().mean().item(),
                         "share_identical": same.float().mean().item()}
        dense = paired({"torch": lambda: net(xp), "ort": lambda: ort_net(xp), "ov": lambda: ov_net(xp)}, rounds=ROUNDS)
        full = paired({"torch": lambda: torch_full(x), "ort": lambda: with_net(ort_net)(x), "ov": lambda: with_net(ov_net)(x)}, rounds=ROUNDS)
        results[name] = {"agreement": agree, "dense": dense, "full": full}
        print(name, "\n agreement", agree, "\n dense net:\n" + fmt(dense), "\n detectAndCompute:\n" + fmt(full), flush=True)
    save("xfeat", results)
