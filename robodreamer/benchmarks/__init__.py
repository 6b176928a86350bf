"""Speed benchmarks: scripts that print numbers and ratios against a same-run baseline."""
