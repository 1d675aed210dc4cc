"""Training machinery shared by every model: the generic Trainer and the four generator training tasks.

Components come from the run's :class:`~cogrobot.assembler.Assembler` and land in its
:class:`~cogrobot.rundir.RunDir`; this package owns how they are trained, not how they are wired.

- :mod:`cogrobot.train.loop`: :class:`Trainer` and the :class:`TrainTask` protocol it trains.
- :mod:`cogrobot.train.data`: deterministic, resumable, rank-sharded batches.
- :mod:`cogrobot.train.state`: safetensors + JSON checkpoints.
- :mod:`cogrobot.train.tasks`: ``autoencoder``, ``text-to-flow``, ``flow-to-video`` and ``sft``.
"""
