"""Command-line tools on top of the nodes and the core: bringup, record, replay, evaluate."""
