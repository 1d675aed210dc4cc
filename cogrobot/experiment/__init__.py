"""The experiment: ``cogrobot run`` as ordered, cached stages over one run directory, and ablations.

- :mod:`.pipeline`: stages, their keys, reuse of finished stages (``run_pipeline``);
- :mod:`.stages`: what ``cogrobot run`` does: build, episodes, prepare, autoencoder, text-to-flow,
  video, evaluate, report;
- :mod:`.scoring`: scoring trained runs on validation clips (the evaluate stage, ``eval-video``, ``eval-flow``);
- :mod:`.ablate`: the same experiment over variants and seeds, as one table.

The top of the library: it uses every layer below (data, models, training, control, evaluation), and
only the CLI sits above it.
"""
