"""Hooks the tests hand to code that runs in other processes (importable there as tests.hooks)."""

import os
from pathlib import Path


def crash_once(marker_dir: str, name: str) -> None:
    """ray_task_hook: the first attempt of a point without a marker file writes it and kills its worker."""
    marker = Path(marker_dir) / f"{name}.crashed"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)  # a crashed worker: Ray retries the task
