"""The glue between the CLI and the library: one module per command family that needs more than
a call (:mod:`~ncactl.commands.evaluation`: ``evaluate`` and ``criticality reach`` on a stored run;
:mod:`~ncactl.commands.report`: ``report``; :mod:`~ncactl.commands.ising`: ``criticality ising``).

Each takes typed arguments and a :class:`~ncactl.store.Store`, so a notebook calls it as the CLI
does; the protocol commands (``pretrain``, ``train``, ``ablate``) call
:func:`ncactl.protocol.run_protocol` directly.
"""
