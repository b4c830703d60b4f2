"""What the commands print and draw: plan summaries, log lines, progress bars, program figures."""
