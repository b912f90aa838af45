"""The batched-fold LOSO trainer : engine (compiled step), scheduler (slots), rundir (disk), runners (commands)."""
