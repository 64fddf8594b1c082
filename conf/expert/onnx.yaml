# @package expert.onnx
# Any ONNX controller of your own (input state [B, n], output u [B, 1]): expert=[ddpg_a,onnx] expert.onnx.path=...
kind: onnx
path: ???
