"""Benchmarks behind `grasp-service bench`: they print figures and ratios measured side by side."""
