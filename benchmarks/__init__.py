"""sonnet-jax benchmarks, one entry point: `python -m benchmarks run --size ci|full` (report.md + report.json),
`python -m benchmarks list`, `python -m benchmarks CASE ...` (one case on its own), `benchmarks/gpu.sh`.

- benchmarks/__main__.py: the entry point; CASES maps each case to its module's ``main``;
- benchmarks/suite.py: runs a plan of cases under a time budget, from cases.py (shapes, case types,
  the plan of each size), loso_case.py, keras_case.py, demo_case.py (one runner per case type),
  machine.py (CPU, memory, RSS), derived.py (ratios, headline) and report.py (report.json, report.md);
- the cases: bench_models.py, keras_ref.py (model steps against the Keras references; `models`),
  bench_winograd.py (`winograd`), bench_latency.py (`latency`), bench_grid.py (a batched gamma x lr
  grid against one run per point; `grid`), cache_check.py (`cache-check`), bench_gpu.py (the
  paper-size 30-fold epoch on one GPU; `gpu`, called by gpu.sh).
"""
