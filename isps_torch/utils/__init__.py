"""Shared infrastructure of the package: the internal interface that every subpackage may import.

Not part of the user API (nothing here is in ``isps_torch.__all__``), but a real interface, not a private
module: ``systems``, ``sim``, ``gp``, ``data``, ``certify`` and ``experiment`` import it, and a module never imports
a private (``_``) module or name of another subpackage (``tests/test_layout.py``).

* :mod:`~isps_torch.utils.types` — :data:`~isps_torch.utils.types.DEFAULT_DTYPE` and the shape aliases
  (``BatchedFn``, ``VectorField``);
* :mod:`~isps_torch.utils.progress` — :func:`~isps_torch.utils.progress.progress_bar`: tqdm on a terminal, a few
  plain lines in a log, a sink in a worker process.

It imports nothing else of the package.
"""
