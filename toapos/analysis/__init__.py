"""Diagnostics, checks, bounds, metrics, figures, reports and the thesis's studies."""
