"""Convolution machinery: the public conv2d and its "auto" choice, pure-XLA formulations, oneDNN FFI."""
