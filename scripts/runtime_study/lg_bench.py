"""Paired timing + match agreement of LightGlue (aliked) / LighterGlue (xfeat) on real features:
eager PyTorch as a2pm runs it (pruning + early exit, fused cross attention), eager PyTorch with
pruning/early exit off, and the fixed-depth ONNX graph in ONNX Runtime (fp32 and dynamic int8)
and OpenVINO.
usage: python lg_bench.py aliked|lighterglue ONNX_FILE [N ...] [--rounds R]"""
import argparse
import numpy as np
import torch

from common import *
from a2pm.point_matchers import _models
from a2pm.point_matchers.xfeat import xfeat_sparse

ap = argparse.ArgumentParser()
ap.add_argument("which")
ap.add_argument("onnx")
ap.add_argument("ns", nargs="*", type=int)
ap.add_argument("--rounds", type=int, default=9)
ap.add_argument("--pair", type=int, default=0)
ap.add_argument("--no-int8", action="store_true")
args = ap.parse_args()
which = args.which
ns = args.ns or ([2048, 1024] if which == "aliked" else [4096])


def features(n):
    """Real features of a strecha pair (640 px long side), extracted as a2pm does."""
    rec = json.loads((DATA / "pairs.jsonl").read_text().splitlines()[args.pair])
    out = []
    for rel in (rec["image0"], rec["image1"]):
        img = load_image(rel)
        if which == "aliked":
            m = _models.aliked("cpu", n)
            x = to_tensor(img).contiguous(memory_format=torch.channels_last)
            with torch.inference_mode():
                f = m.extract(x, resize=None)
            valid = f["keypoint_scores"][0] > 0
            kp, desc = f["keypoints"][0, valid].numpy(), f["descriptors"][0, valid].numpy()
        else:
            f = xfeat_sparse(img, "cpu", {"max_keypoints": n, "detection_threshold": 0.05})
            kp, desc = f["keypoints"], f["descriptors"]
        h, w = img.shape[:2]
        out.append((kp.astype(np.float32), desc.astype(np.float32), np.array([w, h], np.float32)))
    return out


if which == "aliked":
    lg = _models.aliked_lightglue("cpu")
    conf = lg.conf
    th = 0.1

    def torch_run(f0, f1):
        data = {f"image{i}": {"keypoints": torch.from_numpy(k)[None], "descriptors": torch.from_numpy(d)[None],
                              "image_size": torch.from_numpy(s)[None]} for i, (k, d, s) in enumerate((f0, f1))}
        with torch.inference_mode():
            return lg(data)["matches"][0].numpy()
else:
    model = _models.lighterglue("cpu")
    conf = model.net.conf
    th = 0.1

    def torch_run(f0, f1):
        data = {}
        for i, (k, d, s) in enumerate((f0, f1)):
            data[f"keypoints{i}"] = torch.from_numpy(k)[None]
            data[f"descriptors{i}"] = torch.from_numpy(d)[None]
            data[f"image_size{i}"] = torch.from_numpy(s)[None]
        return model(data, min_conf=th)["matches"][0].numpy()


def torch_noprune(f0, f1):
    dc, wc = conf.depth_confidence, conf.width_confidence
    conf.depth_confidence, conf.width_confidence = -1, -1
    try:
        return torch_run(f0, f1)
    finally:
        conf.depth_confidence, conf.width_confidence = dc, wc


def feeds(f0, f1):
    return {"kpts0": f0[0][None], "kpts1": f1[0][None], "desc0": f0[1][None], "desc1": f1[1][None],
            "size0": f0[2][None], "size1": f1[2][None], "threshold": np.array(th, np.float32)}


def to_matches(m0):
    m0 = np.asarray(m0)[0]
    i = np.nonzero(m0 > -1)[0]
    return np.stack([i, m0[i]], -1)


sessions = {"ort": ort_session(STUDY / args.onnx)}
if not args.no_int8:
    sessions["ort_int8"] = ort_session(STUDY / args.onnx.replace(".onnx", "_int8.onnx"))
ovc = ov_compile(STUDY / args.onnx)
ovreq = ovc.create_infer_request()


def rt(name):
    def run(f0, f1):
        if name == "ov":
            r = ovreq.infer(feeds(f0, f1))
            return to_matches(r[ovc.outputs[0]])
        return to_matches(sessions[name].run(["matches0"], feeds(f0, f1))[0])
    return run


def agreement(ref, out):
    a, b = {tuple(x) for x in ref.tolist()}, {tuple(x) for x in out.tolist()}
    return {"n": len(out), "n_ref": len(ref), "identical": len(a & b),
            "share_of_ref_identical": len(a & b) / max(1, len(a)), "jaccard": len(a & b) / max(1, len(a | b))}


runners = {"torch": torch_run, "torch_noprune": torch_noprune, **{k: rt(k) for k in sessions}, "ov": rt("ov")}
results = {}
for n in ns:
    f0, f1 = features(n)
    print(f"--- {which}, N = {len(f0[0])} / {len(f1[0])}", flush=True)
    outs = {k: f(f0, f1) for k, f in runners.items()}
    agree = {k: {"vs_torch_default": agreement(outs["torch"], v), "vs_torch_noprune": agreement(outs["torch_noprune"], v)}
             for k, v in outs.items()}
    for k, v in agree.items():
        print(f"  {k:14s} matches {v['vs_torch_default']['n']:5d}  identical vs torch default "
              f"{v['vs_torch_default']['share_of_ref_identical']:.3f}  vs torch no-prune "
              f"{v['vs_torch_noprune']['share_of_ref_identical']:.3f} (jaccard {v['vs_torch_noprune']['jaccard']:.3f})")
    timing = paired({k: (lambda f=f: f(f0, f1)) for k, f in runners.items()}, rounds=args.rounds,
                    also=("torch_noprune",))
    print(fmt(timing), flush=True)
    results[str(n)] = {"n0": len(f0[0]), "n1": len(f1[0]), "agreement": agree, "timing": timing}
save(f"lg_{which}_{Path(args.onnx).stem}", results)
