"""Benchmarks and their references, outside the product package (`hvs bench` imports them from a checkout)."""
