"""Training: supervised pre-training (and, with the self-training work, 360-MLC and the mean teacher)."""
