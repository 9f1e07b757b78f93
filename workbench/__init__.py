"""The application: the viser workbench (``app``), the Franka bridge process (``bridge``) and the
``dlo`` command line (``cli``). May import ``models`` and ``sim``; nothing imports it back."""
