"""sonnet-jax benchmarks: `python -m benchmarks run --size ci|full` (report.md + report.json), `benchmarks/gpu.sh`.

- benchmarks/suite.py: the LOSO-epoch suite and the report (this package's entry point);
- benchmarks/bench_gpu.py: the paper-size 30-fold epoch on one GPU (called by gpu.sh);
- benchmarks/bench_models.py, keras_ref.py: model-step benchmarks and the Keras references.
"""
