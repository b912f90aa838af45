"""The batched-fold LOSO trainer: program (the jitted pure epoch), engine (programs, fold data, init), scheduler
(the slot table, no JAX), rundir (disk), runners (commands)."""
