"""One module per ``bonestream`` sub-command; each exposes ``register(subparsers)``.

Splitting the command line this way keeps each command's flags next to the code that
uses them; :mod:`service.cli` only lists them. These modules are the one place where
``service`` and ``replay_tools`` are wired together.
"""
