"""Synthetic task generators and their ground truth, one module per task."""
