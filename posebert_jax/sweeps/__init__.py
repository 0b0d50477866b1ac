"""Studies of configurations: running, searching, aggregating."""
