"""Baseline for the keypoint agreement: eager torch NCHW vs the project's channels-last ALIKED."""
import torch, copy
from common import *
from a2pm.point_matchers import _models
def images():
    i0, _ = first_pair()
    yield "640x427", load_image(i0)
    yield "640x640", load_image(i0, 960)[:640, 160:800]   # an area crop of a 960 px resize


m = _models.aliked("cpu", 2048)
m2 = copy.deepcopy(m).to(memory_format=torch.contiguous_format)
with torch.inference_mode():
    for name, img in images():
        x = to_tensor(img)
        ref = m.extract(x.contiguous(memory_format=torch.channels_last), resize=None)
        out = m2.extract(x, resize=None)
        fm1, sm1 = m.extract_dense_map(x.contiguous(memory_format=torch.channels_last)); fm2, sm2 = m2.extract_dense_map(x)
        print(name, "max abs fm", (fm1-fm2).abs().max().item(), "sm", (sm1-sm2).abs().max().item(), kp_agreement(ref, out))
