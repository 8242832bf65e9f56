"""Turning data into decisions: the fill estimator (Algorithm 1), the FLIP policy runtime and its ONNX model."""
