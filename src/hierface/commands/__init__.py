"""One module per ``hierface`` sub-command group.

Each module exposes ``register(subparsers)``, which adds its sub-parser(s) and
sets ``func`` on them to a callable taking the parsed ``argparse.Namespace``
and returning an exit code. :data:`COMMAND_MODULES` lists them in the order
they appear in ``hierface --help``.
"""

COMMAND_MODULES = [
    "hierface.commands.demo_cmd",
    "hierface.commands.corpus_cmd",
    "hierface.commands.synth_cmd",
    "hierface.commands.train_cmd",
    "hierface.commands.modes_cmd",
    "hierface.commands.reconstruct_cmd",
    "hierface.commands.animate_cmd",
    "hierface.commands.analyse_cmd",
    "hierface.commands.evaluate_cmd",
    "hierface.commands.selectk_cmd",
    "hierface.commands.mcgurk_cmd",
    "hierface.commands.serve_cmd",
]
