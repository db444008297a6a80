"""Command-line tools on top of the nodes and the core: record, replay, evaluate, model."""
