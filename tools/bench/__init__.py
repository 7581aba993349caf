"""Benchmarks and golden checks: scripts that print figures (never timed tests).

Each is run as ``python -m tools.bench.NAME [options]`` (``--help`` says which):
``swarm``, ``paper``, ``packing``, ``machine``, ``misses``, ``battery``, ``realism``,
``capture``, ``replay``, ``bridge``, ``zenoh``, ``attacks``, ``monitor``, ``gcs``, and the
golden check ``golden_supervisor``. The tests run some of them small
(``tests/test_bench_scripts.py`` and others).
"""
