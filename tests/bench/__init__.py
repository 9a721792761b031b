"""Benchmarks: the suite ships with the package (:mod:`services.tools.bench`, run by ``clarkeflow
bench``); this folder holds its smoke test and ``python -m tests.bench`` for a checkout."""
