"""Third order: joint jerk limits on top of the second-order profile."""
