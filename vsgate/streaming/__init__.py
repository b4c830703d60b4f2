"""Streaming: the cyclic CSP streamer, its pre-motion checks, statistics and bus load."""
