"""The benchmark suite behind ``clarkeflow bench`` (issue 6): one module per report section.

``math_core``, ``transport``, ``realtime``, ``lockstep`` and ``messages`` each expose
``run(quick: bool, ...) -> dict``, the JSON section of ``out/bench.json``. ``services.tools.bench.report``
orchestrates them. Benchmarks report figures; nothing here asserts on a time.
"""
