"""The `rover-vision` command line: thin commands over the core, the store and the flows."""
