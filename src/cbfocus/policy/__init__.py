"""Inference and persistence: normalizer, diffusion sampling, checkpoints, ONNX backend."""
