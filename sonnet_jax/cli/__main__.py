import sys

from sonnet_jax.cli import main

sys.exit(main())
