"""Thin CLI adapters, one module per subcommand (see n3dr/cli.py for the contract)."""
