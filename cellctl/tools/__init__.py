"""Command-line tools above the simulation harness: each registers its `cellctl` subcommands."""
