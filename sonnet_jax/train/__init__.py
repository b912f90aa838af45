"""The batched-fold LOSO trainer (see sonnet_jax.train.loso)."""
