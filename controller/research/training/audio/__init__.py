"""Training and evaluation of the audio mass estimators (torch, extra `train`)."""
