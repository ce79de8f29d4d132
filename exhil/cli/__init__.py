"""The command line: parses and dispatches (`exhil ...`, `python -m exhil.cli ...`)."""


def main(argv=None) -> int:
    """`exhil`'s entry point; imports the whole CLI only when called (a node's forked child needs none of it)."""
    from exhil.cli.commands import main as commands_main
    return commands_main(argv)
