"""How ALIKED's time splits: dense backbone (extract_dense_map) vs keypoint detection (DKD) + descriptor sampling (SDDH)."""
import time, statistics, torch
from common import *
from a2pm.point_matchers import _models
m = _models.aliked("cpu", 2048)
for size in [(640,427),(640,640)]:
    i0, _ = first_pair(); img = load_image(i0)
    if size == (640,640):
        img = cv2.resize(load_image(i0, 960), None, fx=1, fy=1)[:640, :640]
    x = to_tensor(img).contiguous(memory_format=torch.channels_last)
    T = {"dense":[], "dkd":[], "sddh":[], "full":[]}
    with torch.inference_mode():
        for r in range(8):
            t=time.perf_counter(); fm, sm = m.extract_dense_map(x); t1=time.perf_counter()
            k, s, _ = m.dkd(sm, image_size=None); t2=time.perf_counter()
            d, _ = m.desc_head(fm, k); t3=time.perf_counter()
            m.extract(x, resize=None); t4=time.perf_counter()
            if r>=2:
                T["dense"].append(t1-t); T["dkd"].append(t2-t1); T["sddh"].append(t3-t2); T["full"].append(t4-t3)
    print(img.shape, {k: round(statistics.median(v)*1000,1) for k,v in T.items()})
