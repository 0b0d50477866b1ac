"""Metrics, non-learned baselines, evaluation tasks and reports."""
