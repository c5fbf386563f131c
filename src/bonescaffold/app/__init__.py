"""The design studio: a local web page over one warm workflow (see :mod:`.server`)."""
