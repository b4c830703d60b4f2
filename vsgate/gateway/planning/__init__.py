"""The gateway's planning: the planner processes, the plan wire format, plan queries."""
