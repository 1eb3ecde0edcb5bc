"""The training stage: the only package that imports torch."""
