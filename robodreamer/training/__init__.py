"""Training infrastructure: run logging, checkpoints, the two stages' policies, the loop they share, the
teacher's curricula and the teacher / student stages."""
