"""Training: augmentation (``augment``), the loop (``trainer``), ``v2x-ahd-train`` (``cli``)."""
