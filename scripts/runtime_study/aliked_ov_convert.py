"""Convert ALIKED's dense part to OpenVINO IR directly from PyTorch (ov.convert_model),
the ONNX route fails in OV's ONNX frontend on DeformConv (see REPORT.md)."""
import torch, openvino as ov
from common import *
from aliked_export import Dense
from a2pm.point_matchers import _models
m = _models.aliked("cpu", 2048).to(memory_format=torch.contiguous_format)
import sys
nhwc = len(sys.argv) > 1 and sys.argv[1] == 'nhwc'
net = Dense(m, nhwc).eval()
x = torch.rand(1, 3, 448, 640)
with torch.no_grad():
    om = ov.convert_model(net, example_input=(x,), input=[ov.PartialShape([1, 3, -1, -1])])
ov.save_model(om, str(STUDY / ("aliked_dense_ov_nhwc.xml" if nhwc else "aliked_dense_ov.xml")), compress_to_fp16=False)
print("saved", om.inputs, om.outputs)
