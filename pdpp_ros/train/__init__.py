"""Training: losses, stages, distillation, the loop (DDP-ready)."""
