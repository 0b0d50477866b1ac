"""Work dirs, checkpoints, data parallelism, the pure train step and the loop."""
