"""The command lines of the ``mopp`` tools, one light module per command (argparse and the shared option
vocabulary only): ``mopp COMMAND --help`` builds the parser from here without importing the command, and the
command parses with the same function. The spellings every command shares are in ``vocabulary``."""

__all__ = ["demo", "export", "foxglove", "pareto", "record", "ros2", "slam_offline", "synth", "up", "vocabulary", "web"]
