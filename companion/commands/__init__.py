"""The command line: argparse wiring for each `companion` subcommand (plan, fly, sim, replay, bench, convert)."""
