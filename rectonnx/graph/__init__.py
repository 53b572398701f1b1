"""The ONNX side of the pass, onnx-ir in and out: prepare (load, validate, opset, shapes,
constant folding), nodes (reading attributes), trace (where every tensor sits in the image),
emit / emit_ops (writing the rectified forms)."""
