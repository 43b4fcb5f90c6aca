"""Performance measurements of ncactl (issue 5); run with ``python -m benchmarks.run``.

Benchmarks are not tests: they time a subject against a reference in the same process,
interleaving the repetitions and taking medians, and print the ratio next to its goal.
"""
