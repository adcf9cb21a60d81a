"""Training: the on-disk episode store of scene-graph frames and the trainer."""
