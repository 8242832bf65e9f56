"""Audio estimate of poured mass at runtime: spectrogram features and the ONNX estimators (numpy + onnxruntime)."""
