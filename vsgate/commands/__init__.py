"""Subcommands of the `vsgate` CLI; each module has add_arguments(parser) and run(args) -> int."""
