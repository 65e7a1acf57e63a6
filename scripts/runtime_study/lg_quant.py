"""Dynamic int8 quantization (weights int8, activations quantized on the fly) of an exported
LightGlue graph.  usage: python lg_quant.py lg_aliked_fused_op18.onnx"""
import sys
from onnxruntime.quantization import quantize_dynamic, QuantType
src = sys.argv[1]
dst = src.replace(".onnx", "_int8.onnx")
quantize_dynamic(src, dst, weight_type=QuantType.QInt8)
print("wrote", dst)
