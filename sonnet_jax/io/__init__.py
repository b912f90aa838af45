"""Safe file system operations: locks, atomic writes, output-directory policy."""
