"""Command-line interface: ``ralpmr <command> ...`` (see ``ralpmr --help``)."""
