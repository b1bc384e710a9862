"""Research studies: one-off measurements and probes that answer a question about the model or the benchmark.

Not part of the product (`envs`, `gphys_jax`, `experiments`, `benchmarks`); they import it, never the other
way round. studies/README.md names each study, its question and its command.
"""
