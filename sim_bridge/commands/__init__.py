"""The ``persense`` subcommands that run the world: the simulator (``sim``), the Table 2
campaign (``campaign``), the benchmarks (``bench``) and the closed-loop demo (``demo``). The
ground station's own (``gcs``, ``keys``) are in :mod:`gcs.commands`; the entry point finds
both through the ``persense.commands`` entry points (pyproject.toml)."""
