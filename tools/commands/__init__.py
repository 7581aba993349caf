"""The subcommands of ``mavguard``, one module each (``tools/commands/<name>.py``: a
command ``capture-info`` is ``capture_info``), listed by :data:`tools.cli.COMMANDS`.

Each exposes ``add_parser(subparsers) -> argparse.ArgumentParser`` and ``run(args) ->
int`` and keeps its heavy imports inside ``run``.
"""
