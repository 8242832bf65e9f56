"""Training the FLIP policy in the simulated lab (optional extra `train`): env, trainer, ONNX export."""
