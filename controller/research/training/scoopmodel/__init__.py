"""Training the scoop model (extra `train`): data from the simulated bed, the torch net, ONNX export, evaluation."""
