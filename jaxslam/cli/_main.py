"""Placeholder, replaced by the CLI skeleton."""


def main(argv=None) -> int:
    return 0
