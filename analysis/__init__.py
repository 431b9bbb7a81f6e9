"""Run metrics and (later) the log tools: analyze, plot, compare, replay, verify."""
