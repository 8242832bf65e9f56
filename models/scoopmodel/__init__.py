"""The scoop model of issue 16 at runtime: local height maps, the geometric baseline, the ONNX model, CEM."""
