"""One module per ``pipg`` command; each exposes ``NAME``, ``HELP`` and ``register(subparsers)``.

A command's ``run(args) -> int`` imports what it needs itself, and ``register`` runs only for
the command being run (``pipg --help`` lists the others by ``NAME`` and ``HELP``), so that
``pipg --help`` and the commands' refusals stay instant.
"""
