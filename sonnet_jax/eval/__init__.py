"""Evaluation: jit-compiled metrics and the paper-style reports."""
