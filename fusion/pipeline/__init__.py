"""The application built on the fusion library: ``refine`` (a drive log and a map in, a refined trajectory out),
``fuse_files`` (``g2s fuse`` on files), ``registration_cache``, ``demo``."""
