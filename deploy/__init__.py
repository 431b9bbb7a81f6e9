"""Scenarios, the in-process simulator, the command line and (later) the multi-process launcher."""
