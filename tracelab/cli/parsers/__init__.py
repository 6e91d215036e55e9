"""The parsers of the sub-commands, argparse only: ``tracelab/cli/parsers/<name>.py`` exposes
``register(sub, common)`` which adds the command's parser and returns it.

Kept apart from the handlers (:mod:`tracelab.cli.commands`) so that ``tracelab COMMAND --help``
and bad usage do not import what the command drives (only ``run`` and ``audit`` import the
pipeline here, for the defaults of the method parameters). A command without a module here
(its ``register`` in ``tracelab/cli/commands/<name>.py``, setting ``func``) works the same,
only its ``--help`` costs its imports.
"""
