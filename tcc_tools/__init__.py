"""Evaluation tools on top of the two services: the one-process runner, metrics, studies, traces."""
