"""Training infrastructure: run logging, checkpoints, and the teacher / student loops."""
