"""The ``roboeye`` command: assembly only. One module per command group; each calls importable functions
of the domain, the indexer or the services, and is imported only when its command runs."""
