"""One module per ``farm`` subcommand; each exposes ``register(subparsers)``."""
