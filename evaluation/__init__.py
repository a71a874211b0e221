"""Offline tools that never run on a Jetson: the system evaluation and its report, the
benchmarks, the demo, and the results table (`python -m evaluation.results`) that gathers the
figures of the zoo's cards, docs/benchmarks.json and the system report into docs/results.md
and the README."""
