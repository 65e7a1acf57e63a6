import sys, torch, numpy as np
from common import *
from aliked_export import Dense
from a2pm.point_matchers import _models
path = sys.argv[1]
m = _models.aliked("cpu", 2048)
x = torch.rand(1,3,448,640)
with torch.inference_mode():
    ref = [t.numpy() for t in Dense(m)(x.contiguous(memory_format=torch.channels_last))]
for name in ["ort", "ov"]:
    try:
        if name == "ort":
            s = ort_session(path); out = s.run(None, {"image": x.numpy()})
        else:
            c = ov_compile(path); r = c([x.numpy()]); out = [r[o] for o in c.outputs]
        print(name, [float(np.abs(a-b).max()) for a,b in zip(out, ref)])
    except Exception as e:
        print(name, "FAILED", str(e)[:600])
