"""The ``wmrmoe`` command line: :mod:`.main` is the entry point, :mod:`.eval` the ``eval`` verb,
:mod:`.common` what the command modules share (``train`` lives in :mod:`wmrmoe_ray.training`,
``tune`` in :mod:`wmrmoe_ray.tune.command`, the others where ``main.DELEGATED`` says)."""
