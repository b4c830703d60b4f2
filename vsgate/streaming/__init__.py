"""Streaming: the always-on CSP servo loop, its pre-motion checks, statistics, bus load and the one bring-up."""
