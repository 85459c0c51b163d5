"""Training view (numpy) and PyTorch dataset."""
