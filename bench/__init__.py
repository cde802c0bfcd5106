"""RTHO benchmarks: scripts that write JSON to bench/results and print a table (never pass/fail)."""
