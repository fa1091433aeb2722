"""Performance benchmarks (not tests): ``make bench`` writes benchmarks/results/*.json."""
