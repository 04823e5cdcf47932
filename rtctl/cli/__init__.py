"""The `rtctl` programs: one module per subcommand (``add_arguments`` and ``run``), the table in
:mod:`rtctl.cli.__main__`.  The only place besides :mod:`rtctl.bench` where a module prints to its user."""
