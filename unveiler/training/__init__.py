"""Training: demonstrations, datasets, imitation learning of the selector and the decoder."""
