"""Any ONNX body model through onnxruntime, described by a manifest."""
