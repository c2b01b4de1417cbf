"""Metric evaluators, one module per desideratum (D1 accuracy, ...)."""
