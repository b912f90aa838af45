"""sonnet-jax benchmarks: `python -m benchmarks run --size ci|full` (report.md + report.json), `benchmarks/gpu.sh`.

- benchmarks/suite.py: runs a plan of cases under a time budget (this package's entry point), from
  cases.py (shapes, case types, the plan of each size), loso_case.py, keras_case.py, demo_case.py (one
  runner per case type), machine.py (CPU, memory, RSS), derived.py (ratios, headline) and report.py
  (report.json, report.md);
- benchmarks/bench_gpu.py: the paper-size 30-fold epoch on one GPU (called by gpu.sh);
- benchmarks/bench_models.py, keras_ref.py: model-step benchmarks and the Keras references;
- benchmarks/bench_grid.py: a batched gamma x lr grid against one run per point.
"""
