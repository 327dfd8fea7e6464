"""Task generators of the experiments: synthetic demonstrations and their ground truth, one file per task."""
