"""Performance benchmarks (not tests). Run with ``make bench``; results go to benchmarks/results/."""
