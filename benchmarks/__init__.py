"""Throughput benchmarks of somlab's training (``make bench``; see :mod:`benchmarks.run`)."""
