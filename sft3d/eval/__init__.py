"""Evaluation: the dataset-specific rules, the metric runs over predictions, the paper's baselines."""
