"""Training of the shape/pose autoencoder: losses, the training loop and the ``warpshape-train`` CLI."""
