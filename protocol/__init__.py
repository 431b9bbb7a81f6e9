"""Shared contract of the formation system: errors, the unicycle model, scenarios and messages."""
